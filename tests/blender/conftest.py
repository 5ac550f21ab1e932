"""bpy-module fixtures: the extension installed as a *real* extension, and tiny scenes.

Recipe A of ``shared/reference/blender_conventions.md`` §3.1: an extension repository whose
folder holds a symlink ``radiosity -> <repo>``, then ``extensions_refresh`` + ``enable``. The
add-on therefore runs as ``bl_ext.test_repo.radiosity`` with relative imports, exactly as when a
user installs the zip. ``BLENDER_USER_RESOURCES`` was pointed at a temporary folder by
``tests/conftest.py`` before bpy was imported.

Tests reach the extension's modules through the ``ext`` fixture (``ext.operators.pipeline``,
``ext.core.scene`` ...): that copy of ``core`` is the one the operators use (``import core``
would load a second copy with different classes).
"""
from __future__ import annotations

import importlib
import os
import tempfile

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
import addon_utils  # noqa: E402  (after bpy)

REPO_MODULE = "test_repo"
PACKAGE = f"bl_ext.{REPO_MODULE}.radiosity"


def _install(repo_root):
    folder = tempfile.mkdtemp(prefix="radiosity-ext-repo-")
    os.symlink(str(repo_root), os.path.join(folder, "radiosity"))
    prefs = bpy.context.preferences
    repo = next((r for r in prefs.extensions.repos if r.module == REPO_MODULE), None)
    if repo is None:
        repo = prefs.extensions.repos.new(name="Test", module=REPO_MODULE,
                                          custom_directory=folder, source='USER')
    addon_utils.extensions_refresh(ensure_wheels=True, addon_modules_pending=[PACKAGE])
    mod = addon_utils.enable(PACKAGE, default_set=True, handle_error=None)
    assert mod is not None, f"enabling {PACKAGE} failed"
    return mod


@pytest.fixture(scope="session")
def ext(repo_root):
    """The enabled extension's top-level module (``bl_ext.test_repo.radiosity``)."""
    mod = _install(repo_root)
    yield mod
    addon_utils.disable(PACKAGE, default_set=True, handle_error=None)


def ext_module(name: str):
    """``ext_module("operators.pipeline")`` -> the extension's submodule."""
    return importlib.import_module(f"{PACKAGE}.{name}")


@pytest.fixture
def empty_scene(ext):
    """A fresh empty file (the add-on stays enabled), solution cache cleared."""
    bpy.ops.wm.read_homefile(use_empty=True)
    ext_module("operators.cache").clear(files=True)
    return bpy.context.scene


# ----------------------------------------------------------------------------- scene builders
def material(name, color=(0.8, 0.8, 0.8), emission=None, strength=1.0):
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True       # 5.x: always on (the property is deprecated there)
    bsdf = mat.node_tree.nodes.get("Principled BSDF")
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Roughness"].default_value = 1.0
    if "Specular IOR Level" in bsdf.inputs:
        bsdf.inputs["Specular IOR Level"].default_value = 0.0
    if emission is not None:
        bsdf.inputs["Emission Color"].default_value = (*emission, 1.0)
        bsdf.inputs["Emission Strength"].default_value = strength
    mat.diffuse_color = (*color, 1.0)
    return mat


def quad_object(name, verts, mat, *, uv=True):
    """One mesh object made of quads: ``verts`` (Q, 4, 3), faces wound as given."""
    verts = np.asarray(verts, float).reshape(-1, 4, 3)
    me = bpy.data.meshes.new(name)
    flat = verts.reshape(-1, 3)
    me.from_pydata([tuple(v) for v in flat], [], [tuple(range(4 * i, 4 * i + 4))
                                                   for i in range(len(verts))])
    if uv:
        layer = me.uv_layers.new(name="UVMap")
        # each quad gets its own cell of a grid, so the map does not overlap (lightmap-ready)
        n = int(np.ceil(np.sqrt(len(verts))))
        cell = 1.0 / n
        uvs = []
        for i in range(len(verts)):
            x0, y0 = (i % n) * cell, (i // n) * cell
            pad = 0.1 * cell
            uvs += [(x0 + pad, y0 + pad), (x0 + cell - pad, y0 + pad),
                    (x0 + cell - pad, y0 + cell - pad), (x0 + pad, y0 + cell - pad)]
        layer.uv.foreach_set("vector", np.asarray(uvs, np.float32).ravel())
    me.materials.append(mat)
    me.update()
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def box_quads(lo, hi):
    """The 5 outward quads (no bottom) of an axis-aligned box."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    return [
        [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],    # top +z
        [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],    # -y
        [(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)],    # +y
        [(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)],    # -x
        [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],    # +x
    ]


def grid_quads(n, half=1.0, z=0.0):
    """An n x n grid of upward quads covering [-half, half]^2 at height z."""
    e = np.linspace(-half, half, n + 1)
    return [[(e[i], e[j], z), (e[i + 1], e[j], z), (e[i + 1], e[j + 1], z), (e[i], e[j + 1], z)]
            for j in range(n) for i in range(n)]


BLOCK_LO, BLOCK_HI = (0.3, -0.2, 0.0), (0.7, 0.2, 0.4)
CAMERA_HEIGHT, CAMERA_LENS, SENSOR = 3.0, 50.0, 36.0


def build_room(size=32, with_block=True, floor_cells=1):
    """A 2 x 2 m floor facing up (``floor_cells`` x ``floor_cells`` quads), a 0.4 m block off
    centre (x in [0.3, 0.7]), a 0.6 m emissive quad facing down at 1.5 m above the origin, and a
    camera 3 m above the origin looking straight down. ``size`` x ``size`` pixels.

    The floor point (0.85, 0, 0) is in the block's shadow; (0, 0.85, 0) is as far from the light
    and unoccluded."""
    scene = bpy.context.scene
    white = material("White", (0.7, 0.7, 0.7))
    light = material("Light", (0.0, 0.0, 0.0), emission=(1.0, 1.0, 1.0), strength=10.0)
    quad_object("Floor", grid_quads(floor_cells), white)
    if with_block:
        quad_object("Block", box_quads(BLOCK_LO, BLOCK_HI), white)
    # faces down: wound clockwise seen from above
    quad_object("Light", [[(-0.3, -0.3, 1.5), (-0.3, 0.3, 1.5), (0.3, 0.3, 1.5),
                           (0.3, -0.3, 1.5)]], light, uv=False)
    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens = CAMERA_LENS
    cam_data.sensor_width = SENSOR
    cam_data.sensor_fit = 'AUTO'
    cam = bpy.data.objects.new("Camera", cam_data)
    cam.location = (0.0, 0.0, CAMERA_HEIGHT)
    cam.rotation_euler = (0.0, 0.0, 0.0)          # looks down -Z, image up = +Y
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x = size
    scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    world = bpy.data.worlds.new("World")
    world.color = (0.0, 0.0, 0.0)
    if world.node_tree is not None:
        bg = world.node_tree.nodes.get("Background")
        if bg is not None:
            bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    scene.world = world
    return scene


def floor_pixel(x, y, size):
    """(row, col) of the floor point (x, y, 0) in the top-down camera of :func:`build_room`."""
    half = CAMERA_HEIGHT * (SENSOR / 2) / CAMERA_LENS
    col = int((x / half * 0.5 + 0.5) * size)
    row = int((0.5 - y / half * 0.5) * size)
    return row, col


def fast_settings(scene):
    """Coarse solver settings so a tiny scene solves in well under a second."""
    s = scene.radiosity
    s.refine_tolerance = 5e-3
    s.min_element_area = 2e-3
    s.visibility_rays = 4
    s.rays = 4
    s.samples_per_pixel = 1
    return s


def room_writing_to(tmp_path, size):
    """:func:`build_room` with :func:`fast_settings`, writing its outputs (no EXR) to
    ``tmp_path / "out"``."""
    scene = build_room(size)
    s = fast_settings(scene)
    s.output_dir = str(tmp_path / "out") + os.sep
    s.write_exr = False
    return scene


def image_pixels(img):
    """An Image datablock's pixels as (H, W, C) float32, row 0 at the top."""
    w, h = img.size
    px = np.empty(w * h * img.channels, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(h, w, img.channels)[::-1]


def read_exr_with_blender(path):
    """(H, W, C) float32 of an EXR file read by Blender itself (row 0 at the top)."""
    img = bpy.data.images.load(str(path))
    try:
        img.colorspace_settings.is_data = True            # no view/colour conversion
        return image_pixels(img).copy()
    finally:
        bpy.data.images.remove(img)


# Test modules import these helpers as ``from blender_conftest import ...``: a unique name, so
# that another conftest.py elsewhere in tests/ can never shadow this one.
import sys as _sys  # noqa: E402
_sys.modules.setdefault("blender_conftest", _sys.modules[__name__])
