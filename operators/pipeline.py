"""The service every entry point calls: the buttons, the CLI, the render engine and the demo.

Each operation runs in three steps:

1. :func:`prepare` (main thread): read the settings, gather the scene (``operators/gather.py``),
   look the solution up in the cache, read the meshes to bake. Raises
   :class:`core.scene.SceneError` (bad input).
2. :func:`compute` (worker thread or inline; no bpy): solve when needed, then the local pass
   (render, vertex points or lightmap texels). Raises :class:`core.settings.Cancelled` when the
   cancel event is set; nothing has been written to the .blend or to the output folder then.
3. :func:`apply` (main thread): write everything back in one step (image datablock, EXR / PNG,
   colour attributes, lightmaps) and store the statistics in ``scene.radiosity.last_stats``.

:func:`run` chains the three synchronously (background mode, CLI, tests).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from . import cache
from .jobs import Progress, run_sync

OPERATIONS = ("solve", "render", "solve_and_render", "bake_vertex", "bake_lightmaps")
RENDER_IMAGE_NAME = "Radiosity Render"
VERTEX_ATTRIBUTE = "Radiosity"
LIGHTMAP_UV_DEFAULT = "Lightmap"

# ---------------------------------------------------------------------------------- data
@dataclass
class Prepared:
    operation: str
    scene_name: str
    core_scene: object
    solver: object
    local: object
    key: str
    solution: object = None          # from the cache, or None: compute() solves
    solution_source: str = ""        # "memory" / "file" / "" (to be solved)
    use_file_cache: bool = True
    camera: object = None
    meshes: list = field(default_factory=list)          # MeshArrays to bake
    lightmaps: list = field(default_factory=list)       # (MeshArrays, resolution, margin)
    warnings: list = field(default_factory=list)
    announced: list = field(default_factory=list)      # warnings gathering printed already
    output_dir: str = ""
    output_name: str = "render"
    write_exr: bool = True
    write_png: bool = False
    lightmap_preview: bool = False
    lightmap_hdr: bool = False
    lightmap_png: bool = False
    seconds: dict = field(default_factory=dict)

    @property
    def renders(self) -> bool:
        return self.operation in ("render", "solve_and_render")


@dataclass
class Result:
    solution: object
    solution_source: str                                 # "memory", "file" or "solved"
    image: Optional[np.ndarray] = None                   # (H, W, 3) float32 radiance
    render_stats: dict = field(default_factory=dict)
    vertex: list = field(default_factory=list)           # (MeshArrays, (L,3) radiance, stats)
    lightmaps: list = field(default_factory=list)        # (MeshArrays, (R,R,3) radiance)
    lightmap_texels: list = field(default_factory=list)  # per lightmap: texels shaded
    seconds: dict = field(default_factory=dict)
    cache_file: Optional[str] = None
    warnings: list = field(default_factory=list)         # found while computing


# ---------------------------------------------------------------------------------- prepare
def output_folder(scene_settings, warnings: list) -> str:
    """The absolute output folder; a '//' path of an unsaved file goes to the extension's
    user folder (:func:`cache.user_folder`)."""
    import bpy
    raw = scene_settings.output_dir or "//radiosity/"
    if raw.startswith("//") and not bpy.data.filepath:
        path = os.path.join(cache.user_folder("unsaved"), raw[2:])
        warnings.append(f"the .blend is not saved: writing to {path}")
        return os.path.normpath(path)
    return os.path.normpath(bpy.path.abspath(raw))


def lightmap_uv_name(ob) -> Optional[str]:
    """The UV map a lightmap of ``ob`` uses, or None if it has none of that name."""
    uvs = ob.data.uv_layers
    want = ob.radiosity_lightmap.uv_map
    if want:
        return want if uvs.get(want) is not None else None
    if uvs.get(LIGHTMAP_UV_DEFAULT) is not None:
        return LIGHTMAP_UV_DEFAULT
    return uvs.active.name if uvs.active is not None else None


def _named_objects(scene, names) -> list:
    missing = [n for n in names if scene.objects.get(n) is None]
    if missing:
        from ..core.scene import SceneError
        raise SceneError(f"no object named {', '.join(missing)} in scene {scene.name!r}")
    return [scene.objects[n] for n in names]


def lightmap_objects(scene, names=None) -> list:
    """Objects to bake lightmaps for: ``names`` if given, else the enabled mesh objects."""
    if names is not None:
        obs = _named_objects(scene, names)
    else:
        obs = [ob for ob in scene.objects if ob.type == 'MESH' and ob.radiosity_lightmap.enabled]
    return [ob for ob in obs if ob.type == 'MESH']


def vertex_objects(scene, names=None) -> list:
    """Meshes to bake vertex radiosity on: ``names`` if given (an empty list is none, not all),
    else every mesh object not hidden from rendering."""
    if names is not None:
        return [ob for ob in _named_objects(scene, names) if ob.type == 'MESH']
    return [ob for ob in scene.objects if ob.type == 'MESH' and not ob.hide_render]


def rendered_object_names(depsgraph) -> set:
    """Names of the objects whose own faces a gather of the depsgraph takes (what the render
    sees; :func:`operators.gather.renders_in_cycles`, the gather's own test)."""
    from .gather import render_visible_collections, renders_in_cycles
    cols = render_visible_collections(depsgraph.view_layer)
    return {(inst.object.original or inst.object).name for inst in depsgraph.object_instances
            if not inst.is_instance and renders_in_cycles(inst, cols)}


def rendered_mesh_names(context, scene) -> list:
    """Names of the mesh objects of ``scene`` the render sees (``--all``), in scene order."""
    seen = rendered_object_names(_depsgraph_of(context, scene))
    return [ob.name for ob in scene.objects if ob.type == 'MESH' and ob.name in seen]


def lightmap_objects_to_bake(context, scene, names=None) -> list:
    """:func:`lightmap_objects` without those a bake would skip (not rendered, linked), before
    any gather: they need no UV map either."""
    seen = rendered_object_names(_depsgraph_of(context, scene))
    return [ob for ob in lightmap_objects(scene, names)
            if bake_skip_reason(ob, seen, writes_mesh=False) is None]


def bake_skip_reason(ob, gathered: set, writes_mesh: bool) -> Optional[str]:
    """Why ``ob`` cannot be baked (None if it can): results would be black or lost."""
    if ob.library is not None or (writes_mesh and not ob.data.is_editable):
        lib = ob.library or ob.data.library
        where = f" from {lib.filepath}" if lib is not None else ""
        return (f"{'it' if ob.library is not None else 'its mesh'} is linked{where} and a bake "
                f"would not be saved (make it local first)")
    if ob.name not in gathered:
        return ("it is not rendered (hidden from rendering or in the viewport, or in a disabled "
                "or excluded collection), so the solution has no light for it")
    return None


def check_output_files(folder: str, name: str, suffixes) -> None:
    """SceneError if an image the run would write is a folder or a read-only file, checked
    before any work, like the folder itself."""
    from ..core.scene import SceneError
    for suffix in suffixes:
        path = os.path.join(folder, name + suffix)
        if os.path.isdir(path):
            raise SceneError(f"cannot write the image {path}: a folder has that name (change "
                             f"Output > Image Name, or remove the folder)")
        if os.path.exists(path) and not os.access(path, os.W_OK):
            raise SceneError(f"cannot overwrite the image {path}: it is read-only (change "
                             f"Output > Image Name, or make the file writable)")


def check_output_folder(path: str) -> None:
    """SceneError unless the folder ``path`` exists and is writable or can be made, checked
    before any work (a run must not end in a failed write). A folder made for the check is
    removed again: a cancelled or failed run leaves the disk as it was."""
    from ..core.scene import SceneError
    path = os.path.abspath(path)
    missing, probe = [], path
    while not os.path.exists(probe):
        missing.append(probe)
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if missing:
        try:
            os.makedirs(path)
        except OSError as e:
            raise SceneError(f"cannot create the output folder {path}: {e.strerror or e} "
                             f"(Output > Output Folder)") from None
        for d in missing:                         # deepest first
            try:
                os.rmdir(d)
            except OSError:
                break
    elif not os.path.isdir(path) or not os.access(path, os.W_OK | os.X_OK):
        raise SceneError(f"cannot write to the output folder {path} (Output > Output Folder)")


def prepare(context, scene, operation: str, *, depsgraph=None, objects=None, report=None,
            overrides: Optional[dict] = None) -> Prepared:
    """Main-thread step: settings, gather, cache lookup and mesh reading.

    ``context`` may be None when ``depsgraph`` is given (the render engine). ``objects`` limits
    the bake to these object names. ``overrides`` replaces scene settings for this run only
    (the CLI's options), e.g. ``{"method": "C", "output_dir": "/tmp/x"}``.
    """
    if operation not in OPERATIONS:
        raise ValueError(f"unknown operation {operation!r}")
    from ..core.scene import SceneError
    from .gather import gather_scene
    from .meshdata import read_mesh

    t0 = time.perf_counter()
    props = scene.radiosity
    solver = props.to_solver_settings()
    local = props.to_local_settings()
    ov = dict(overrides or {})
    auto_importance = props.refine_for == 'AUTO' and "importance" not in ov
    camera_in_key = props.refine_for == 'CAMERA' or ov.get("importance") == "camera"
    for k in list(ov):
        hit = [t for t in (solver, local) if hasattr(t, k)]
        for target in hit:              # 'seed' is in both
            setattr(target, k, type(getattr(target, k))(ov[k]))
        if hit:
            ov.pop(k)
    from ..core.settings import validate_local
    validate_local(local)
    check_bake_targets(scene, operation, objects)      # before the gather's seconds
    if depsgraph is None:
        depsgraph = _depsgraph_of(context, scene)
    core_scene, warnings = gather_scene(depsgraph if context is None else context, scene,
                                        report=report)
    warnings = list(warnings or [])
    announced = list(warnings)           # gathering printed and reported each as it found it
    core_scene.validate()
    if auto_importance:
        # Renders (and a Solve, whose solution the next Render reuses) refine for the camera;
        # bakes, and scenes without a camera, for the whole scene.
        solver.importance = "camera" if (core_scene.camera is not None
                                         and not operation.startswith("bake")) else "scene"
    key = cache.solution_key(core_scene, solver, camera_in_key=camera_in_key)
    use_file = bool(ov.pop("cache_to_file", props.cache_to_file))
    sol, where = cache.lookup(key, core_scene, use_file=use_file)
    prep = Prepared(operation=operation, scene_name=scene.name, core_scene=core_scene,
                    solver=solver, local=local, key=key, solution=sol,
                    solution_source=where or "", use_file_cache=use_file, warnings=warnings,
                    announced=announced)
    prep.output_name = ov.pop("output_name", props.output_name) or "render"
    prep.write_exr = bool(ov.pop("write_exr", props.write_exr))
    prep.write_png = bool(ov.pop("write_png", props.write_png))
    prep.lightmap_preview = bool(ov.pop("lightmap_preview", props.lightmap_preview))
    prep.lightmap_hdr = bool(ov.pop("lightmap_hdr", props.lightmap_hdr))
    prep.lightmap_png = bool(ov.pop("lightmap_png", props.lightmap_png))
    out = ov.pop("output_dir", None)
    writes = (operation in ("bake_lightmaps",)
              or (prep.renders and (prep.write_exr or prep.write_png)))
    if writes:                          # only runs that write files resolve (and warn about) it
        prep.output_dir = os.path.abspath(out) if out else output_folder(props, warnings)
        check_output_folder(prep.output_dir)
        if prep.renders:
            check_output_files(prep.output_dir, prep.output_name,
                               [x for x, on in ((".exr", prep.write_exr), (".png", prep.write_png))
                                if on])

    if prep.renders:
        if core_scene.camera is None:
            why = getattr(getattr(core_scene, "gather_source", None), "camera_problem", None)
            raise SceneError(why or "the scene has no camera: add one (or set Scene > Camera) to "
                             "render")
        prep.camera = core_scene.camera
    elif operation in ("bake_vertex", "bake_lightmaps"):
        vertex = operation == "bake_vertex"
        gathered = rendered_object_names(depsgraph)
        skipped = []

        def skip(ob, why):
            skipped.append(f"{ob.name}: {why}")
            warnings.append(f"{ob.name}: {why}; skipped")

        if vertex:
            for ob in vertex_objects(scene, objects):
                why = bake_skip_reason(ob, gathered, writes_mesh=True)
                if why:
                    skip(ob, why)
                    continue
                if ob.data.users > 1 and any(m.object_name != ob.name
                                             and m.mesh_name == ob.data.name
                                             for m in prep.meshes):
                    skip(ob, "shares its mesh with another object (make it single-user to bake "
                             "it separately)")
                    continue
                m = read_mesh(ob, depsgraph, uv_name=_active_uv(ob))
                if len(m.corner_positions) != m.n_corners_original:
                    skip(ob, "its modifiers change the topology (apply them to bake vertex "
                             "radiosity)")
                    continue
                prep.meshes.append(m)
            if not prep.meshes:
                raise SceneError("no mesh to bake vertex radiosity on" + _reasons(skipped))
        else:
            obs = lightmap_objects(scene, objects)
            kept = []
            for ob in obs:                 # skipped objects first: they need no UV map
                why = bake_skip_reason(ob, gathered, writes_mesh=False)
                if why:
                    skip(ob, why)
                else:
                    kept.append(ob)
            obs = kept
            no_uv = [ob.name for ob in obs if lightmap_uv_name(ob) is None]
            if no_uv:
                raise SceneError(f"no lightmap UV map on {', '.join(no_uv)}: add one, or let Bake "
                                 f"Lightmaps create '{LIGHTMAP_UV_DEFAULT}' with Lightmap Pack")
            res_override = ov.pop("lightmap_resolution", None)
            if res_override is not None and int(res_override) < 4:
                raise SceneError(f"lightmap resolution must be at least 4 texels, got "
                                 f"{res_override}")
            for ob in obs:
                lm = ob.radiosity_lightmap
                m = read_mesh(ob, depsgraph, uv_name=lightmap_uv_name(ob))
                prep.lightmaps.append((m, int(lm.resolution if res_override is None
                                              else res_override), int(lm.margin)))
            if not prep.lightmaps:
                raise SceneError("no lightmap to bake" + _reasons(skipped))
    if ov:
        raise ValueError(f"unknown settings: {', '.join(sorted(ov))}")
    prep.seconds["gather"] = time.perf_counter() - t0
    return prep


#: The error of a lightmap bake with no object to bake, and what to change.
NO_LIGHTMAP = ("no object has a lightmap enabled: enable Object Properties > Radiosity Lightmap "
               "> Bake Lightmap on the objects to bake (on the command line: --objects NAME ... "
               "or --all, every mesh the render sees)")


def check_bake_targets(scene, operation: str, objects) -> None:
    """SceneError, before any gather, when a bake has no object to bake: an empty selection,
    no object with a lightmap enabled, no mesh, or a named object that is missing or no mesh."""
    from ..core.scene import SceneError
    if operation not in ("bake_vertex", "bake_lightmaps"):
        return
    if objects is not None and not objects:
        raise SceneError("no mesh is selected: select the meshes to bake, or turn off "
                         "Selected Only")
    if operation == "bake_lightmaps":
        obs = lightmap_objects(scene, objects)
        if not obs:
            if objects is None:
                raise SceneError(NO_LIGHTMAP)
            raise SceneError(f"none of {', '.join(objects)} is a mesh: lightmaps are baked on "
                             f"mesh objects")
    elif not vertex_objects(scene, objects):
        raise SceneError("no mesh to bake vertex radiosity on" + (
            f": none of {', '.join(objects)} is a mesh" if objects else
            ": the scene has no mesh visible to the render"))


def _reasons(skipped: list) -> str:
    if not skipped:
        return ""
    more = f" (and {len(skipped) - 3} more)" if len(skipped) > 3 else ""
    return ": " + "; ".join(skipped[:3]) + more


def _depsgraph_of(context, scene):
    """The evaluated depsgraph of ``scene`` (which may differ from the context's)."""
    if scene == context.scene:
        return context.evaluated_depsgraph_get()
    vl = next((v for v in scene.view_layers if v.use), scene.view_layers[0])
    with context.temp_override(scene=scene, view_layer=vl):
        import bpy
        return bpy.context.evaluated_depsgraph_get()


def _active_uv(ob) -> Optional[str]:
    uvs = ob.data.uv_layers
    for layer in uvs:
        if getattr(layer, "active_render", False):
            return layer.name
    return uvs.active.name if uvs.active is not None else None


def progress_weights(prep: Prepared) -> list:
    w = [("solve", 0.0 if prep.solution is not None else 3.0)]
    if prep.renders:
        w.append(("render", 2.0))
    elif prep.operation == "bake_vertex":
        w.append(("shade", 2.0))
    elif prep.operation == "bake_lightmaps":
        w.append(("bake", 2.0))
    return w


# ---------------------------------------------------------------------------------- compute
def compute(prep: Prepared, progress: Progress, cancel=None) -> Result:
    """Worker step: pure core calls on the prepared arrays. Never touches bpy."""
    from ..core.settings import check_cancel
    seconds = {}
    sol, source, cache_file = prep.solution, prep.solution_source, None
    if sol is None:
        from ..core.solver import solve
        t = time.perf_counter()
        sol = solve(prep.core_scene, prep.solver, progress=progress.phase("solve"), cancel=cancel)
        seconds["solve"] = time.perf_counter() - t
        source = "solved"
        check_cancel(cancel)
        cache_file = cache.store(prep.key, sol, use_file=prep.use_file_cache)
    res = Result(solution=sol, solution_source=source, seconds=seconds, cache_file=cache_file)
    check_cancel(cancel)
    if prep.renders:
        from ..core.render import render_image
        t = time.perf_counter()
        img, st = render_image(sol, prep.camera, prep.local, progress=progress.phase("render"),
                               cancel=cancel)
        seconds["render"] = time.perf_counter() - t
        res.image = np.asarray(img, np.float32)
        res.render_stats = dict(st or {})
    elif prep.operation == "bake_vertex":
        from ..core.local_pass import shade_points
        from .meshdata import corner_points, triangle_polygons
        t = time.perf_counter()
        total = sum(len(m.corner_positions) for m in prep.meshes) or 1
        done = 0
        for m in prep.meshes:
            check_cancel(cancel)
            tri_poly = triangle_polygons(prep.core_scene, m.tri_positions, m.tri_face_normals,
                                         m.object_name)
            pts, nrm, poly = corner_points(m, tri_poly, prep.core_scene.offset_scale)
            rad = np.zeros((len(pts), 3), np.float64)
            ok = poly >= 0
            stats = {}
            if ok.any():
                base = done / total
                share = len(pts) / total
                cb = progress.phase("shade")
                sub = (lambda ph, f, b=base, s=share: cb(ph, b + s * f))
                uv = None
                if getattr(prep.core_scene, "poly_uv", None) is not None and m.corner_uv is not None:
                    uv = m.corner_uv[ok]
                r = shade_points(sol, pts[ok], nrm[ok], poly[ok], prep.local, uv=uv,
                                 progress=sub, cancel=cancel)
                rad[ok] = np.asarray(r.radiosity, np.float64)
                stats = dict(getattr(r, "stats", {}) or {})
            stats["unmapped_corners"] = int((~ok).sum())
            if not ok.any():
                res.warnings.append(f"{m.object_name}: none of its faces is in the solution; "
                                    f"its attribute holds no light")
            res.vertex.append((m, (rad / np.pi).astype(np.float32), stats))
            done += len(pts)
        seconds["shade"] = time.perf_counter() - t
    elif prep.operation == "bake_lightmaps":
        from ..core.bake import bake_lightmap
        from .meshdata import triangle_polygons
        t = time.perf_counter()
        n = len(prep.lightmaps) or 1
        for i, (m, resolution, margin) in enumerate(prep.lightmaps):
            check_cancel(cancel)
            tri_poly = triangle_polygons(prep.core_scene, m.tri_positions, m.tri_face_normals,
                                         m.object_name)
            keep = tri_poly >= 0
            cb = progress.phase("bake")
            sub = (lambda ph, f, i=i: cb(f"{m.object_name} {ph}", (i + f) / n))
            lm = bake_lightmap(sol, m.tri_uv[keep], m.tri_positions[keep],
                               m.tri_corner_normals[keep], tri_poly[keep], resolution,
                               prep.local, margin=margin, progress=sub, cancel=cancel,
                               return_details=True)
            over = lm.stats.get("texels_overlapping", 0)
            if over:
                res.warnings.append(f"{m.object_name}: its lightmap UV map overlaps ({over} "
                                    f"texels lie in two or more faces; each shows one face's "
                                    f"light): give every face its own UV space")
            if not lm.stats.get("texels_covered", 0):
                res.warnings.append(f"{m.object_name}: no face of it covers a texel of its "
                                    f"lightmap (the UV map is empty, outside [0, 1] or too small "
                                    f"for {resolution} x {resolution})")
            res.lightmaps.append((m, np.asarray(lm.image, np.float32)))
            res.lightmap_texels.append(int(lm.stats.get("texels_covered", 0)))
        seconds["bake"] = time.perf_counter() - t
    check_cancel(cancel)
    return res


# ---------------------------------------------------------------------------------- apply
def summarize(prep: Prepared, res: Result) -> dict:
    """The json-able statistics of a run (what the panel's "Last Run" shows)."""
    from ..core.settings import worker_threads
    st = dict(getattr(res.solution, "stats", {}) or {})
    solved_from = set(getattr(getattr(res.solution, "scene", None), "warnings", None) or [])
    links = st.get("links")
    if links is None and isinstance(st.get("links_by_kind"), dict):
        links = int(sum(st["links_by_kind"].values()))
    out = {"operation": prep.operation, "scene": prep.scene_name,
           "solution": res.solution_source, "solution_key": prep.key,
           "method": prep.local.method, "rays_per_point": prep.local.rays,
           "ray_allocation": prep.local.ray_allocation,
           "samples_per_pixel": prep.local.samples_per_pixel,
           "threads": worker_threads(getattr(prep.local, "threads", 0)),
           "polygons": prep.core_scene.n_polygons,
           "elements": st.get("elements"), "leaf_elements": st.get("leaf_elements"),
           "links": links, "rays": st.get("rays"),
           "iterations": st.get("iterations"), "residual": st.get("residual"),
           "converged": st.get("converged"),
           "solver_seconds": st.get("seconds"),
           # Gather warnings first, then the solver's own (memory budget, row corrections...):
           # a solution's stats also hold the warnings of the gather it was solved from, which
           # may be stale when the solution is reused.
           "warnings": list(prep.warnings) + [w for w in st.get("warnings", [])
                                              if w not in prep.warnings
                                              and w not in solved_from] + list(res.warnings),
           "announced_warnings": list(prep.announced)}
    seconds = dict(prep.seconds)
    seconds.update(res.seconds)
    out["seconds"] = {k: round(float(v), 4) for k, v in seconds.items()}
    out["total_seconds"] = round(float(sum(seconds.values())), 4)
    if res.image is not None:
        h, w = res.image.shape[:2]
        rs = res.render_stats
        out["width"], out["height"] = int(w), int(h)
        shadow = rs.get("shadow_rays")
        if shadow is not None:
            out["shadow_rays"] = int(shadow)
            out["rays_per_pixel"] = float(shadow) / float(w * h)
        elif rs.get("rays_per_pixel") is not None:
            out["rays_per_pixel"] = float(rs["rays_per_pixel"])
        if rs.get("links_per_pixel") is not None:
            out["links_per_pixel"] = float(rs["links_per_pixel"])
        out["render_stats"] = _jsonable(rs)
    if res.vertex:
        out["points"] = int(sum(len(r) for _, r, _ in res.vertex))
        out["objects"] = [m.object_name for m, _, _ in res.vertex]
        sr = [s.get("shadow_rays") for _, _, s in res.vertex if s.get("shadow_rays") is not None]
        if sr:
            out["shadow_rays"] = int(sum(sr))
    if res.lightmaps:
        out["objects"] = [m.object_name for m, _ in res.lightmaps]
        # the texels shaded (those a face covers), not the gutter that dilation fills
        out["points"] = int(sum(res.lightmap_texels))
        out["texels"] = int(sum(lm.shape[0] * lm.shape[1] for _, lm in res.lightmaps))
    return _jsonable(out)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    return str(x)


def image_metadata(stats: dict) -> dict:
    """EXR header attributes of a render (strings and numbers only)."""
    md = {"radiosity:method": stats.get("method"),
          "radiosity:rays_per_point": stats.get("rays_per_point"),
          "radiosity:ray_allocation": stats.get("ray_allocation"),
          "radiosity:samples_per_pixel": stats.get("samples_per_pixel"),
          "radiosity:elements": stats.get("elements"), "radiosity:links": stats.get("links"),
          "radiosity:rays_per_pixel": stats.get("rays_per_pixel"),
          "radiosity:solution": stats.get("solution"),
          "radiosity:seconds": json.dumps(stats.get("seconds", {})),
          "radiosity:total_seconds": stats.get("total_seconds")}
    return {k: v for k, v in md.items() if v is not None}


def apply(context, prep: Prepared, res: Result) -> dict:
    """Main-thread step: write every result back; returns the run's statistics."""
    import bpy
    from . import writeback

    scene = bpy.data.scenes.get(prep.scene_name)
    if scene is None:
        raise RuntimeError(f"scene {prep.scene_name!r} was removed while the job ran")
    t = time.perf_counter()
    stats = summarize(prep, res)
    files = []
    if res.image is not None:
        files += writeback.write_render(context, scene, res.image, prep, image_metadata(stats))
    if res.vertex:
        stats["warnings"] += writeback.write_vertex_colors(res.vertex)
    if res.lightmaps:
        lm_files, warn = writeback.write_lightmaps(res.lightmaps, prep)
        files += lm_files
        stats["warnings"] += warn
    prep.seconds["write"] = time.perf_counter() - t
    stats["seconds"]["write"] = round(prep.seconds["write"], 4)
    stats["files"] = files
    if res.cache_file:
        stats["cache_file"] = res.cache_file
        try:
            stats["cache_file_mb"] = round(os.path.getsize(res.cache_file) / 2 ** 20, 1)
        except OSError:
            pass
    scene.radiosity.last_stats = json.dumps(stats)
    return stats


# ---------------------------------------------------------------------------------- run
def run(context, scene, operation: str, *, objects=None, overrides=None, progress_sink=None,
        cancel=None, report=None) -> dict:
    """prepare → compute → apply on this thread; returns the statistics."""
    prep = prepare(context, scene, operation, objects=objects, overrides=overrides,
                   report=report)
    progress = Progress(progress_weights(prep), sink=progress_sink)
    res = run_sync(lambda p, c: compute(prep, p, c), progress, cancel)
    return apply(context, prep, res)


def warnings_to_report(stats: dict) -> list:
    """The run's warnings that were not printed and reported while gathering: what the end of a
    run reports, so that each warning reaches the user once (the Last Run panel lists all)."""
    said = set(stats.get("announced_warnings") or [])
    return [w for w in stats.get("warnings", []) if w not in said]


_SOLUTION_WORDS = {"solved": "solved now", "memory": "solution reused from memory",
                   "file": "solution read from the cache file"}


def format_summary(stats: dict) -> str:
    """One line for reports and the console."""
    parts = [stats.get("operation", "").replace("_", " ")]
    # Surface elements are the leaves, as the solver's warnings count them.
    if stats.get("leaf_elements") is not None:
        parts.append(f"{stats['leaf_elements']:,} surface elements")
    if stats.get("links") is not None:
        parts.append(f"{stats['links']:,} links")
    said = _SOLUTION_WORDS.get(stats.get("solution"), f"solution {stats.get('solution')}")
    if stats.get("cache_file_mb") is not None:
        said += f" (cached: {stats['cache_file_mb']:,.1f} MB)"
    parts.append(said)
    if stats.get("rays_per_pixel") is not None:
        parts.append(f"{stats['rays_per_pixel']:.1f} rays/pixel")
    if stats.get("points") is not None:
        what = "texels shaded" if stats.get("operation") == "bake_lightmaps" else "points"
        parts.append(f"{stats['points']:,} {what}")
    parts.append(f"{stats.get('total_seconds', 0):.2f} s")
    return ", ".join(parts)
