"""Settings stored in the .blend: ``Scene.radiosity``, ``Object.radiosity_lightmap``, and the
run-time job state ``WindowManager.radiosity_job`` (not saved, drawn as the progress bar).

The scene settings map one to one onto :class:`core.settings.SolverSettings` and
:class:`core.settings.LocalPassSettings` (``to_solver_settings`` / ``to_local_settings``); their
``threads`` come from Blender's own *Render > Performance > Threads* (:func:`performance_threads`).
"""
from __future__ import annotations

import json

import bpy
import numpy as np
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from ..core.settings import LocalPassSettings, SolverSettings

_SOLVER_DEFAULTS = SolverSettings()


def _f(x) -> float:
    """A FloatProperty value (float32) as the shortest decimal that round-trips, so that the
    panel's 2e-4 is the core's 2e-4 (and the solution cache key does not depend on the route)."""
    return float(str(np.float32(x)))

_LOCAL_DEFAULTS = LocalPassSettings()


def performance_threads(scene) -> int:
    """The core's ``threads`` for ``scene``: Blender's *Render > Performance > Threads*, the fixed
    count, or in Auto-Detect the count Blender itself would render with (the machine's cores,
    or ``blender -t N``'s N: Blender reports it in ``render.threads``)."""
    return max(int(scene.render.threads), 1)

METHOD_ITEMS = (
    ('A', "A: Leaf Radiosity",
     "Stored radiosity of the element under each point. Fastest, blocky: shows the mesh of "
     "elements"),
    ('A_SMOOTH', "A: Smoothed",
     "Leaf radiosity interpolated between neighbouring elements. Fast, smooth, but shadows "
     "stay as coarse as the elements"),
    ('B', "B: Form Factors",
     "Exact point form factor to every linked source with the stored visibility. No rays; "
     "shadow edges as coarse as the elements"),
    ('C', "C: All Rays",
     "Form factors plus shadow rays for every link. Most accurate and slowest"),
    ('D', "D: Rays to Lights",
     "Shadow rays only towards primary light sources (emitters, lamps, sky); stored visibility "
     "for indirect light. Sharp direct shadows, moderate cost"),
    ('E', "E: Ray Budget",
     "A fixed number of rays per point, importance-sampled over the links. Cost independent of "
     "the number of links; unbiased, with some noise"),
    ('F', "F: Ray Budget, Visible Skipped",
     "As E, but links known to be fully visible get no rays. Usually the best speed for a "
     "given error (default)"),
)


class RadiositySettings(bpy.types.PropertyGroup):
    """Scene-level settings of the global pass, the local pass and the outputs."""

    # ---------------------------------------------------------------- local pass
    method: EnumProperty(
        name="Method", items=METHOD_ITEMS, default=_LOCAL_DEFAULTS.method,
        description="How the local pass computes the light at each shaded point")
    rays: IntProperty(
        name="Rays per Point", default=_LOCAL_DEFAULTS.rays, min=1, soft_max=256,
        description="Shadow-ray budget per point (E, F) or per link (C, D). More rays: less "
                    "noise in shadows, proportionally more time")
    ray_allocation: EnumProperty(
        name="Ray Allocation",
        items=(('CONTRIBUTION', "Contribution",
                "The paper's rule: each link gets rays in proportion to the light it brought "
                "in the global pass"),
               ('UNCERTAINTY', "Uncertainty",
                "Rays in proportion to the light a link brings times how uncertain its "
                "visibility is, shared over the pixels (texels, vertices) too (Rays per Point "
                "is then their mean): fewer rays to links every global-pass ray passed and to "
                "pixels in the open, more in penumbrae. Less noise for the same rays")),
        # The panel's default is not the core's (LocalPassSettings keeps the paper's eq. 5,
        # E and F as the paper defines them): at equal rays it has 0.4-0.6x the paper's 4x4
        # noise on every shared scene (bench/README.md), in about the same time, both unbiased.
        default='UNCERTAINTY',
        description="How methods E and F share their ray budget among the links")
    samples_per_pixel: IntProperty(
        name="Samples per Pixel", default=_LOCAL_DEFAULTS.samples_per_pixel, min=1,
        soft_max=64,
        description="Camera samples per pixel (stratified, box filter). Smoother edges and less "
                    "noise; render time grows linearly")
    seed: IntProperty(
        name="Seed", default=_LOCAL_DEFAULTS.seed, min=0,
        description="Random seed of ray sampling (results are reproducible)")

    # ---------------------------------------------------------------- global pass
    refine_tolerance: FloatProperty(
        name="Refinement Tolerance", default=_SOLVER_DEFAULTS.refine_tolerance, min=1e-7,
        max=0.5, precision=6, step=0.001,
        description="A link is subdivided while the power it may carry in error exceeds this "
                    "share of the scene's emitted power (refining for the camera: of the "
                    "image's mean radiosity). Smaller: more elements and links, slower solve, "
                    "smaller error")
    min_element_area: FloatProperty(
        name="Minimum Element Size", default=_SOLVER_DEFAULTS.min_element_area, min=1e-9,
        max=0.5, precision=7, step=0.0001,
        description="Smallest element, as a share of the scene's total surface area. Smaller: "
                    "finer shadows in the solution, more memory and time")
    refine_for: EnumProperty(
        name="Refine For",
        items=(('AUTO', "Automatic", "The camera's view when rendering, the whole scene when "
                "baking"),
               ('CAMERA', "Camera View", "Subdivide where the camera's image would change "
                "(view importance): far, unseen surfaces stay coarse. Moving the camera "
                "solves again (Automatic reuses the solution)"),
               ('SCENE', "Whole Scene", "Subdivide every surface alike, for bakes and for "
                "rendering from any view")),
        default='AUTO',
        description="What the global pass refines for. A small room on a huge ground plane "
                    "needs the camera's view: relative to the whole scene, the room is too "
                    "small to be refined")
    memory_budget_mb: FloatProperty(
        name="Memory Budget (MB)", default=_SOLVER_DEFAULTS.memory_budget_mb, min=16.0,
        description="Refinement stops (with a warning) before elements and links exceed this")
    iteration_tolerance: FloatProperty(
        name="Iteration Tolerance", default=_SOLVER_DEFAULTS.iteration_tolerance, min=1e-9,
        max=0.5, precision=6, step=0.001,
        description="Solving stops when radiosity changes by less than this (relative). "
                    "Smaller: more iterations, less error in the light that bounced")
    max_iterations: IntProperty(
        name="Max Iterations", default=_SOLVER_DEFAULTS.max_iterations, min=1,
        description="Hard limit on solver iterations (the run is then reported as not "
                    "converged)")
    visibility_rays: IntProperty(
        name="Visibility Rays", default=_SOLVER_DEFAULTS.visibility_rays, min=1, soft_max=256,
        description="Rays estimating the visibility of each partly visible link in the global "
                    "pass. More: less error in the solution, slower refinement")
    row_normalisation: BoolProperty(
        name="Normalise Closed Rooms", default=_SOLVER_DEFAULTS.row_normalisation,
        description="Where an element sees surfaces all round (a closed room), scale its "
                    "links to cover exactly its view: keeps a closed room with very bright "
                    "walls from losing light when the links are too coarse, at the cost of "
                    "moving light between near and far surfaces. The Last Run "
                    "panel's row correction says how much it would correct")

    # ---------------------------------------------------------------- outputs
    output_dir: StringProperty(
        name="Output Folder", subtype='DIR_PATH', default="//radiosity/",
        description="Where images and lightmaps are written ('//' is the .blend's folder; an "
                    "unsaved file writes to the extension's user folder)")
    output_name: StringProperty(
        name="Image Name", default="render",
        description="File name (without extension) of the rendered image")
    write_exr: BoolProperty(
        name="Save EXR", default=True,
        description="Save the render as linear OpenEXR with the run's statistics as metadata")
    write_png: BoolProperty(
        name="Save PNG", default=False,
        description="Also save a PNG through the scene's view transform")
    cache_to_file: BoolProperty(
        name="Cache Solution on Disk", default=True,
        description="Keep the solution in a file (the extension's user folder) so that it "
                    "survives restarts; it is reused while geometry, materials, lights and "
                    "solver settings are unchanged")
    lightmap_preview: BoolProperty(
        name="Preview in Material", default=False,
        description="Add an Image Texture node 'Radiosity Lightmap' (with its UV Map node) "
                    "holding the baked lightmap to each of the object's materials. Nothing "
                    "is reconnected: the material renders as before")
    lightmap_hdr: BoolProperty(
        name="Also Save HDR", default=False,
        description="Save each lightmap as Radiance .hdr too (linear, for engines that want it)")
    lightmap_png: BoolProperty(
        name="Also Save PNG", default=False,
        description="Save each lightmap as an 8-bit PNG too, through the scene's view "
                    "transform (for viewing; loses the dynamic range)")

    # ---------------------------------------------------------------- last run (read-only)
    last_stats: StringProperty(
        name="Last Run", default="", options={'HIDDEN'},
        description="Statistics of the last run (JSON)")

    def stats(self) -> dict:
        try:
            return json.loads(self.last_stats) if self.last_stats else {}
        except ValueError:
            return {}

    def to_solver_settings(self) -> SolverSettings:
        return SolverSettings(
            refine_tolerance=_f(self.refine_tolerance),
            min_element_area=_f(self.min_element_area),
            iteration_tolerance=_f(self.iteration_tolerance),
            max_iterations=int(self.max_iterations),
            visibility_rays=int(self.visibility_rays),
            row_normalisation=bool(self.row_normalisation),
            memory_budget_mb=_f(self.memory_budget_mb),
            seed=int(self.seed),
            importance="camera" if self.refine_for == 'CAMERA' else "scene",
            threads=performance_threads(self.id_data))

    def to_local_settings(self) -> LocalPassSettings:
        return LocalPassSettings(method=str(self.method), rays=int(self.rays),
                                 samples_per_pixel=int(self.samples_per_pixel),
                                 ray_allocation=str(self.ray_allocation).lower(),
                                 seed=int(self.seed),
                                 threads=performance_threads(self.id_data))


class RadiosityLightmapSettings(bpy.types.PropertyGroup):
    """Per-object lightmap settings."""

    enabled: BoolProperty(
        name="Bake Lightmap", default=False,
        description="Include this object when baking lightmaps")
    resolution: IntProperty(
        name="Resolution", default=128, min=4, soft_max=4096, max=16384,
        description="Width and height of the lightmap in texels. Time grows with its square")
    uv_map: StringProperty(
        name="UV Map", default="",
        description="UV map that lays out the lightmap (empty: a map named 'Lightmap' if "
                    "present, else the active one). The map must not overlap")
    margin: IntProperty(
        name="Margin", default=4, min=0, soft_max=32,
        description="Texels the lightmap is extended past its UV islands (gutter), so that "
                    "bilinear and mip-mapped lookups never read black")
    image: PointerProperty(
        name="Lightmap", type=bpy.types.Image,
        description="The last baked lightmap of this object")


class RadiosityJobState(bpy.types.PropertyGroup):
    """Progress of the running job (window manager: not saved, not undone)."""

    running: BoolProperty(name="Running", default=False)
    progress: FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0, subtype='FACTOR')
    status: StringProperty(name="Status", default="")


classes = (RadiositySettings, RadiosityLightmapSettings, RadiosityJobState)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.radiosity = PointerProperty(type=RadiositySettings)
    bpy.types.Object.radiosity_lightmap = PointerProperty(type=RadiosityLightmapSettings)
    bpy.types.WindowManager.radiosity_job = PointerProperty(type=RadiosityJobState)


def unregister():
    del bpy.types.WindowManager.radiosity_job
    del bpy.types.Object.radiosity_lightmap
    del bpy.types.Scene.radiosity
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
