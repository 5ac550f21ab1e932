"""Bad input from Blender (issue 9): no light, an empty scene, NaN coordinates, degenerate and
mirrored objects, absurd settings, and cancellation at every phase.

Every case must end in a clear report message -- no traceback on the console or in the message --
and leave the .blend exactly as it was: the same datablocks, the same mesh data (hashed), the same
images, settings and statistics, no file in the output folder and no half-made solution in the
cache.
"""
from __future__ import annotations

import hashlib
import json
import os
import threading
import warnings

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_conftest import (build_room, ext_module, fast_settings,  # noqa: E402
                              image_pixels)

SIZE = 16
OPERATORS = ("solve", "render", "solve_and_render", "bake_vertex", "bake_lightmaps")
COLLECTIONS = ("objects", "meshes", "materials", "images", "cameras", "lights", "worlds",
               "collections", "node_groups", "textures", "scenes", "actions")


# ------------------------------------------------------------------------------ the .blend state
def _hash_array(h, arr):
    a = np.ascontiguousarray(arr)
    h.update(str(a.shape).encode())
    h.update(a.tobytes())


def _mesh_hash(me) -> str:
    """Vertices, faces, every attribute (colour attributes included) and every UV map."""
    h = hashlib.sha1()
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    _hash_array(h, co)
    lv = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", lv)
    _hash_array(h, lv)
    for a in sorted(me.attributes, key=lambda a: a.name):
        h.update(f"{a.name}:{a.domain}:{a.data_type}".encode())
        if a.data_type in ("FLOAT_COLOR", "BYTE_COLOR"):
            buf = np.empty(len(a.data) * 4, np.float32)
            a.data.foreach_get("color", buf)
            _hash_array(h, buf)
        elif a.data_type in ("FLOAT", "INT", "BOOLEAN"):
            buf = np.empty(len(a.data), np.float32 if a.data_type == "FLOAT" else np.int32
                           if a.data_type == "INT" else bool)
            a.data.foreach_get("value", buf)
            _hash_array(h, buf)
        elif a.data_type in ("FLOAT_VECTOR", "FLOAT2"):
            n = 3 if a.data_type == "FLOAT_VECTOR" else 2
            buf = np.empty(len(a.data) * n, np.float32)
            a.data.foreach_get("vector", buf)
            _hash_array(h, buf)
    for uv in me.uv_layers:
        h.update(uv.name.encode())
        buf = np.empty(len(uv.data) * 2, np.float32)
        uv.data.foreach_get("uv", buf)
        _hash_array(h, buf)
    return h.hexdigest()


def _image_hash(img) -> str:
    h = hashlib.sha1()
    h.update(f"{img.name}:{tuple(img.size)}:{img.filepath}".encode())
    if img.has_data and img.size[0] * img.size[1] > 0:
        px = np.empty(img.size[0] * img.size[1] * img.channels, np.float32)
        img.pixels.foreach_get(px)
        _hash_array(h, px)
    return h.hexdigest()


def blend_state() -> dict:
    """Everything an operation could change in the .blend (after a depsgraph update, so that new
    objects' world matrices are current)."""
    bpy.context.view_layer.update()
    scene = bpy.context.scene
    return {
        "counts": {c: len(getattr(bpy.data, c)) for c in COLLECTIONS},
        "names": {c: sorted(x.name for x in getattr(bpy.data, c)) for c in COLLECTIONS},
        "meshes": {m.name: _mesh_hash(m) for m in bpy.data.meshes},
        "images": {i.name: _image_hash(i) for i in bpy.data.images},
        "objects": {o.name: (tuple(round(x, 9) for row in o.matrix_world for x in row),
                             o.radiosity_lightmap.enabled, o.radiosity_lightmap.uv_map,
                             o.radiosity_lightmap.image.name if o.radiosity_lightmap.image else None)
                    for o in bpy.data.objects},
        "materials": {m.name: sorted(n.name for n in m.node_tree.nodes) if m.node_tree else []
                      for m in bpy.data.materials},
        "settings": {k: getattr(scene.radiosity, k) for k in
                     ("method", "rays", "samples_per_pixel", "refine_tolerance",
                      "min_element_area", "visibility_rays", "memory_budget_mb", "last_stats")},
        "camera": scene.camera.name if scene.camera else None,
    }


def files_in(folder) -> list:
    out = []
    for root, _, names in os.walk(folder):
        out += [os.path.join(root, n) for n in names]
    return sorted(out)


def make_room(out_dir):
    """The tiny room of blender_conftest with fast settings, PNG output into ``out_dir`` and a
    lightmap enabled on the floor (so that every operation has something to do)."""
    scene = build_room(SIZE)
    s = fast_settings(scene)
    s.output_dir = str(out_dir) + os.sep
    s.write_exr = False
    s.write_png = True
    floor = bpy.data.objects["Floor"]
    floor.radiosity_lightmap.enabled = True
    floor.radiosity_lightmap.resolution = 8
    floor.radiosity_lightmap.uv_map = "UVMap"
    return scene


@pytest.fixture
def room(ext, empty_scene, tmp_path):
    return make_room(tmp_path / "out")


def run_operator(name):
    """Call ``bpy.ops.radiosity.<name>``; returns (result or None, error message or None)."""
    op = getattr(bpy.ops.radiosity, name)
    try:
        return op(), None
    except RuntimeError as e:
        return None, str(e)


def assert_clean_failure(name, expect, before, capsys, out_dir=None):
    """The operator fails with a message matching ``expect`` (lower-case substring), prints no
    traceback, and changes nothing."""
    result, msg = run_operator(name)
    captured = capsys.readouterr()
    assert result is None and msg is not None, f"{name} did not fail ({result})"
    assert expect in msg.lower(), (name, msg)
    assert "Traceback" not in msg and "Traceback" not in captured.out + captured.err, \
        captured.out + captured.err
    assert blend_state() == before, name
    if out_dir is not None:
        assert files_in(out_dir) == [], name


# ------------------------------------------------------------------------------ no light, empty
def test_no_light_is_reported_by_every_operator(ext, room, tmp_path, capsys):
    bsdf = bpy.data.materials["Light"].node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Emission Strength"].default_value = 0.0
    before = blend_state()
    for name in OPERATORS:
        assert_clean_failure(name, "no light", before, capsys, tmp_path / "out")


def test_empty_scene_is_reported_by_every_operator(ext, empty_scene, tmp_path, capsys):
    empty_scene.radiosity.output_dir = str(tmp_path / "out") + os.sep
    before = blend_state()
    for name in OPERATORS:
        result, msg = run_operator(name)
        captured = capsys.readouterr()
        assert result is None, name
        assert ("empty" in msg or "no mesh" in msg or "no object" in msg), (name, msg)
        assert "Traceback" not in msg + captured.out + captured.err
        assert blend_state() == before, name
    assert files_in(tmp_path / "out") == []


def test_only_empty_meshes_is_reported(ext, empty_scene, capsys):
    """A sun and a mesh object without faces: nothing to light."""
    me = bpy.data.meshes.new("Nothing")
    bpy.context.scene.collection.objects.link(bpy.data.objects.new("Nothing", me))
    sun = bpy.data.lights.new("Sun", 'SUN')
    bpy.context.scene.collection.objects.link(bpy.data.objects.new("Sun", sun))
    before = blend_state()
    assert_clean_failure("solve", "no mesh faces", before, capsys)


# ------------------------------------------------------------------------------ bad geometry
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_nan_or_infinite_coordinates_name_the_object(ext, room, tmp_path, capsys, value):
    me = bpy.data.objects["Block"].data
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    co[4] = value
    me.vertices.foreach_set("co", co)
    me.update()
    before = blend_state()
    for name in ("solve", "solve_and_render", "bake_vertex"):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            result, msg = run_operator(name)
        captured = capsys.readouterr()
        assert result is None and "nan or infinite" in msg.lower() and "Block" in msg, msg
        assert "Traceback" not in msg + captured.out + captured.err
        # the message alone: no numpy warnings about the bad values on the console
        assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], \
            [str(w.message) for w in caught]
        assert blend_state() == before
    assert files_in(tmp_path / "out") == []


def test_object_scaled_to_zero_is_dropped_and_reported(ext, room):
    """A block scaled to (0, 0, 0): its faces have no area. The solve still runs (the rest of the
    scene is fine) and says how many faces it ignored; the image has no NaN."""
    bpy.data.objects["Block"].scale = (0.0, 0.0, 0.0)
    assert bpy.ops.radiosity.solve_and_render() == {'FINISHED'}
    st = json.loads(room.radiosity.last_stats)
    assert st["polygons"] == 2                     # floor + light; the block's 5 faces dropped
    px = image_pixels(bpy.data.images["Radiosity Render"])
    assert np.all(np.isfinite(px)) and px[..., :3].max() > 0


def test_everything_scaled_to_zero_is_an_error(ext, room, tmp_path, capsys):
    for ob in bpy.data.objects:
        if ob.type == 'MESH':
            ob.scale = (0.0, 0.0, 0.0)
    before = blend_state()
    result, msg = run_operator("solve")
    captured = capsys.readouterr()
    assert result is None and ("zero area" in msg or "no mesh faces" in msg or "no light" in msg), msg
    assert "Traceback" not in msg + captured.out + captured.err
    assert blend_state() == before


def test_negative_scale_mirrors_and_still_solves(ext, room):
    """Negative scales are mirrors, not errors: a block mirrored in y and a floor mirrored in z
    solve like the originals (same polygon count, converged, finite residual)."""
    assert bpy.ops.radiosity.solve() == {'FINISHED'}
    ref = json.loads(room.radiosity.last_stats)
    bpy.data.objects["Block"].scale = (1.0, -1.0, 1.0)         # mirror about its origin (y = 0)
    bpy.data.objects["Floor"].scale = (1.0, 1.0, -1.0)         # flat: a z mirror is a no-op shape
    assert bpy.ops.radiosity.solve() == {'FINISHED'}
    st = json.loads(room.radiosity.last_stats)
    assert st["polygons"] == ref["polygons"] and st["converged"]
    assert np.isfinite(st["residual"])


# ------------------------------------------------------------------------------ absurd settings
def test_panel_settings_are_clamped_to_sane_values(ext, room):
    """The panel cannot hold 0 rays or negative sizes: Blender clamps to the properties' minima,
    and the clamped settings solve and render."""
    s = room.radiosity
    s.rays = 0
    s.visibility_rays = -3
    s.samples_per_pixel = 0
    s.min_element_area = -1.0
    s.refine_tolerance = -1.0
    s.memory_budget_mb = -5.0
    s.max_iterations = 0
    assert s.rays >= 1 and s.visibility_rays >= 1 and s.samples_per_pixel >= 1
    assert s.min_element_area > 0 and s.refine_tolerance > 0 and s.memory_budget_mb > 0
    assert s.max_iterations >= 1
    s.refine_tolerance = 5e-3            # keep the test fast (min is 1e-7)
    s.min_element_area = 2e-3
    assert bpy.ops.radiosity.solve_and_render() == {'FINISHED'}


SPP_DIAGNOSIS = ("core/render.py render_image: `spp = max(int(settings.samples_per_pixel), 1)` "
                 "renders samples_per_pixel <= 0 with 1 sample without a word (CLI --spp 0 exits "
                 "0). Validate it like `rays` in LocalPass.shade: a SceneError 'samples per pixel "
                 "must be at least 1'")
RES_DIAGNOSIS = ("operators/pipeline.py prepare: `int(res_override or lm.resolution)` takes an "
                 "override of 0 for 'not given' and bakes at the object's resolution (CLI "
                 "--lightmap-resolution 0 exits 0); test `is not None` and reject values below "
                 "the property's minimum (4) with a SceneError naming the resolution")


@pytest.mark.parametrize("override, expect", [
    ({"rays": 0}, "at least 1 ray"),
    ({"rays": -4}, "at least 1 ray"),
    ({"visibility_rays": 0}, "visibility rays"),
    ({"min_element_area": -1.0}, "minimum element"),
    ({"min_element_area": 2.0}, "minimum element"),
    ({"refine_tolerance": 0.0}, "refinement tolerance"),
    ({"iteration_tolerance": -1.0}, "iteration tolerance"),
    ({"memory_budget_mb": -1.0}, "memory budget"),
    ({"samples_per_pixel": 0}, "samples per pixel"),
    ({"samples_per_pixel": -2}, "samples per pixel"),
])
def test_absurd_overrides_are_clear_errors(ext, room, tmp_path, override, expect):
    """Settings given to the service directly (the CLI's options) bypass the panel's limits: each
    absurd value is a SceneError whose message names the setting, raised before anything is
    written, and the .blend is unchanged."""
    pipeline = ext_module("operators.pipeline")
    SceneError = ext_module("core.scene").SceneError
    before = blend_state()
    with pytest.raises(SceneError) as e:
        pipeline.run(bpy.context, room, "solve_and_render", overrides=override)
    assert expect in str(e.value).lower(), str(e.value)
    assert blend_state() == before
    assert files_in(tmp_path / "out") == []


@pytest.mark.parametrize("args, expect", [
    (["render", "--rays", "0"], "argument --rays: must be 1 or more"),
    (["render", "--visibility-rays", "-1"], "argument --visibility-rays: must be 1 or more"),
    (["render", "--min-element-area", "-0.5"], "argument --min-element-area: must be a number"),
    (["render", "--spp", "0"], "argument --spp: must be 1 or more"),
    (["bake-lightmaps", "--lightmap-resolution", "0"], "argument --lightmap-resolution"),
    (["bake-lightmaps", "--lightmap-resolution", "-8"], "argument --lightmap-resolution"),
])
def test_absurd_cli_options_exit_1_with_a_message(ext, room, tmp_path, capsys, args, expect):
    cli = ext_module("operators.cli")
    before = blend_state()
    code = cli.main(args + ["--output", str(tmp_path / "cli")])
    captured = capsys.readouterr()
    assert code in (1, 2), (code, captured.err)
    assert expect in captured.err, captured.err
    assert "Traceback" not in captured.out + captured.err, captured.err
    assert blend_state() == before
    assert files_in(tmp_path / "cli") == []


def test_tiny_memory_budget_stops_cleanly(ext, room):
    """A 1 MB budget (the CLI allows it) with settings that would refine a lot: the refinement
    stops, the user is told (a warning in the run's statistics, which the operator reports), and
    the render still comes out finite."""
    pipeline = ext_module("operators.pipeline")
    st = pipeline.run(bpy.context, room, "solve_and_render",
                      overrides={"memory_budget_mb": 1.0, "refine_tolerance": 1e-6,
                                 "min_element_area": 1e-8})
    assert np.all(np.isfinite(image_pixels(bpy.data.images["Radiosity Render"])))
    assert any("memory budget" in w for w in st["warnings"]), st["warnings"]


# ------------------------------------------------------------------------------ cancellation
@pytest.mark.parametrize("operation", ["solve_and_render", "bake_vertex", "bake_lightmaps"])
def test_cancel_at_every_phase_changes_nothing(ext, empty_scene, tmp_path, operation):
    """For every progress phase the operation goes through (hierarchy, refine, solve, camera
    rays, edges, shade, bake ...), cancel the moment it starts: Cancelled is raised, the .blend
    is unchanged (mesh hashes, images, datablocks, settings), no file is written, and no
    solution is cached unless the solve had finished before the cancel."""
    pipeline = ext_module("operators.pipeline")
    cache = ext_module("operators.cache")
    Cancelled = ext_module("core.settings").Cancelled
    # 1. the phases of an uncancelled run (in a scratch copy of the room)
    scene = make_room(tmp_path / "scratch")
    phases = []

    def record(fraction, status):
        phase = status.rsplit(" ", 1)[0]
        if phase not in phases:
            phases.append(phase)
    pipeline.run(bpy.context, scene, operation, progress_sink=record)
    assert len(phases) >= 3, phases
    # 2. a pristine room, cancelled at each phase
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = make_room(tmp_path / "out")
    before = blend_state()
    key = pipeline.prepare(bpy.context, scene, operation).key
    solved = False
    for phase in phases:
        cache.clear(files=True)
        cancel = threading.Event()

        def sink(fraction, status, phase=phase):
            if status.rsplit(" ", 1)[0] == phase:
                cancel.set()
        with pytest.raises(Cancelled):
            pipeline.run(bpy.context, scene, operation, progress_sink=sink, cancel=cancel)
        assert cancel.is_set(), phase
        assert blend_state() == before, phase
        assert files_in(tmp_path / "out") == [], phase
        solved = solved or not phase.startswith("solve")
        if not solved:
            assert key not in cache.in_memory(), phase
            assert not os.path.exists(cache.file_for(key)), phase
