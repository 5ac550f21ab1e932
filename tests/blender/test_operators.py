"""The operators on tiny built scenes: outputs, reuse of the solution, cancel, error reports."""
from __future__ import annotations

import json
import os
import threading

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_conftest import (build_room, ext_module, fast_settings, floor_pixel,  # noqa: E402
                              image_pixels, room_writing_to)

SIZE = 32


@pytest.fixture
def room(ext, empty_scene, tmp_path):
    scene = room_writing_to(tmp_path, SIZE)       # tests that check the EXR turn it on
    scene.radiosity.output_name = "frame"
    return scene


def stats(scene):
    return json.loads(scene.radiosity.last_stats)


def snapshot():
    """What a run may change: datablock names, colour attributes, object settings."""
    return {
        "images": sorted(i.name for i in bpy.data.images),
        "meshes": sorted(m.name for m in bpy.data.meshes),
        "attributes": {m.name: sorted(a.name for a in m.color_attributes)
                       for m in bpy.data.meshes},
        "uv": {m.name: sorted(u.name for u in m.uv_layers) for m in bpy.data.meshes},
        "lightmap_images": {o.name: (o.radiosity_lightmap.image.name
                                     if o.radiosity_lightmap.image else None)
                            for o in bpy.data.objects},
        "stats": bpy.context.scene.radiosity.last_stats,
    }


def files_in(folder):
    out = []
    for root, _, names in os.walk(folder):
        out += [os.path.join(root, n) for n in names]
    return sorted(out)


# ------------------------------------------------------------------------------ errors
def test_empty_scene_is_an_error_report(ext, empty_scene):
    with pytest.raises(RuntimeError) as e:
        bpy.ops.radiosity.solve()
    msg = str(e.value)
    assert ("empty" in msg or "no mesh" in msg) and "Traceback" not in msg


def test_render_without_camera_is_an_error_report(ext, room):
    room.camera = None
    bpy.data.objects.remove(bpy.data.objects["Camera"])
    before = snapshot()
    with pytest.raises(RuntimeError) as e:
        bpy.ops.radiosity.render()
    assert "no camera" in str(e.value)
    assert snapshot() == before


# ------------------------------------------------------------------------------ solve + cache
def test_solve_reports_statistics_and_caches(ext, room):
    cache = ext_module("operators.cache")
    assert bpy.ops.radiosity.solve() == {'FINISHED'}
    st = stats(room)
    assert st["operation"] == "solve" and st["solution"] == "solved"
    assert st["polygons"] == 7                      # floor + 5 block faces + light
    assert st["elements"] >= st["polygons"] and st["links"] > 0
    assert st["seconds"]["solve"] > 0
    path = cache.file_for(st["solution_key"])
    assert os.path.isfile(path)
    # memory first, then the file, then nothing once cleared
    assert bpy.ops.radiosity.solve() == {'FINISHED'}
    assert stats(room)["solution"] == "memory" and "solve" not in stats(room)["seconds"]
    cache.clear(files=False)
    assert bpy.ops.radiosity.solve() == {'FINISHED'}
    assert stats(room)["solution"] == "file"
    assert stats(room)["elements"] == st["elements"] and stats(room)["links"] == st["links"]
    assert bpy.ops.radiosity.clear_solution() == {'FINISHED'}
    assert not os.path.exists(path)
    assert bpy.ops.radiosity.solve() == {'FINISHED'}
    assert stats(room)["solution"] == "solved"


def test_solution_key_follows_the_camera_only_when_refined_for_it(ext, room):
    pipeline = ext_module("operators.pipeline")
    assert room.radiosity.refine_for == 'AUTO'
    prep = pipeline.prepare(bpy.context, room, "solve")
    assert prep.solver.importance == "camera"
    assert pipeline.prepare(bpy.context, room, "bake_vertex").solver.importance == "scene"
    # Automatic: refined for the camera of the solve, reused when the camera moves
    key = prep.key
    room.camera.location.x += 0.3
    assert pipeline.prepare(bpy.context, room, "solve").key == key
    # Camera View: keyed by the camera, so a camera move re-solves for the new view
    room.radiosity.refine_for = 'CAMERA'
    key = pipeline.prepare(bpy.context, room, "solve").key
    room.camera.location.x -= 0.3
    key2 = pipeline.prepare(bpy.context, room, "solve").key
    assert key2 != key
    room.radiosity.refine_for = 'SCENE'
    prep = pipeline.prepare(bpy.context, room, "solve")
    assert prep.solver.importance == "scene" and prep.key not in (key, key2)
    assert pipeline.prepare(bpy.context, room, "solve",
                            overrides={"importance": "camera"}).solver.importance == "camera"


def test_solution_key_ignores_camera_and_follows_materials_and_settings(ext, room):
    pipeline = ext_module("operators.pipeline")
    key = pipeline.prepare(bpy.context, room, "solve").key
    room.camera.location.x += 0.3
    room.camera.rotation_euler.x += 0.1
    assert pipeline.prepare(bpy.context, room, "solve").key == key
    bsdf = bpy.data.materials["White"].node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (0.5, 0.7, 0.7, 1.0)
    key2 = pipeline.prepare(bpy.context, room, "solve").key
    assert key2 != key
    bpy.data.objects["Block"].location.x -= 0.1
    key3 = pipeline.prepare(bpy.context, room, "solve").key
    assert key3 not in (key, key2)
    room.radiosity.refine_tolerance *= 2
    assert pipeline.prepare(bpy.context, room, "solve").key not in (key, key2, key3)


def test_settings_overrides_reach_the_core(ext, room):
    pipeline = ext_module("operators.pipeline")
    prep = pipeline.prepare(bpy.context, room, "solve",
                            overrides={"method": "C", "rays": 7, "seed": 5,
                                       "visibility_rays": 3, "ray_allocation": "uncertainty"})
    assert (prep.local.method, prep.local.rays, prep.local.seed) == ("C", 7, 5)
    assert prep.local.ray_allocation == "uncertainty"
    # the panel's setting reaches the core too (the uncertainty allocation by default, not the
    # core's paper's one)
    assert pipeline.prepare(bpy.context, room, "solve").local.ray_allocation == "uncertainty"
    room.radiosity.ray_allocation = 'CONTRIBUTION'
    try:
        assert pipeline.prepare(bpy.context, room, "solve").local.ray_allocation == \
            "contribution"
    finally:
        room.radiosity.ray_allocation = 'UNCERTAINTY'
    assert (prep.solver.visibility_rays, prep.solver.seed) == (3, 5)
    with pytest.raises(ValueError, match="unknown settings: bogus"):
        pipeline.prepare(bpy.context, room, "solve", overrides={"bogus": 1})


# ------------------------------------------------------------------------------ cancel
def test_cancel_during_solve_changes_nothing(ext, room, tmp_path):
    pipeline = ext_module("operators.pipeline")
    jobs = ext_module("operators.jobs")
    cache = ext_module("operators.cache")
    Cancelled = ext_module("core.settings").Cancelled
    before = snapshot()
    prep = pipeline.prepare(bpy.context, room, "solve")
    seen = []

    def sink(fraction, status):                  # "Esc" at the first progress report
        seen.append(status)
        job.cancel.set()

    job = jobs.Job(lambda p, c: pipeline.compute(prep, p, c),
                   jobs.Progress(pipeline.progress_weights(prep), sink=sink))
    job.start()
    job.join(120)
    job.finish()
    assert job.done and isinstance(job.error, Cancelled), job.error_traceback
    assert seen and seen[0].startswith("solve")
    assert snapshot() == before
    assert files_in(tmp_path / "out") == []
    assert not jobs.is_running()
    # no half-made solution was kept
    assert prep.key not in cache.in_memory()
    assert not os.path.exists(cache.file_for(prep.key))


def test_cancel_during_render_changes_nothing(ext, room, tmp_path):
    pipeline = ext_module("operators.pipeline")
    Cancelled = ext_module("core.settings").Cancelled
    assert bpy.ops.radiosity.solve() == {'FINISHED'}
    before = snapshot()
    cancel = threading.Event()

    def sink(fraction, status):
        if status.startswith("render"):
            cancel.set()

    with pytest.raises(Cancelled):
        pipeline.run(bpy.context, room, "render", progress_sink=sink, cancel=cancel)
    assert cancel.is_set()
    assert snapshot() == before
    assert files_in(tmp_path / "out") == []


# ------------------------------------------------------------------------------ render
def test_render_image_matches_core(ext, room, tmp_path):
    render = ext_module("core.render")
    cache = ext_module("operators.cache")
    pipeline = ext_module("operators.pipeline")
    room.radiosity.write_png = True
    room.radiosity.method = 'D'          # shadow rays to the light for every point
    assert bpy.ops.radiosity.solve_and_render() == {'FINISHED'}
    st = stats(room)
    assert st["method"] == "D"
    img = bpy.data.images["Radiosity Render"]
    assert tuple(img.size) == (SIZE, SIZE) and img.is_float
    px = image_pixels(img)
    assert np.all(px[..., 3] == 1.0)
    # the same solution and camera through the core directly
    prep = pipeline.prepare(bpy.context, room, "render")
    sol, where = cache.lookup(st["solution_key"], prep.core_scene)
    assert where == "memory"
    ref, rstats = render.render_image(sol, prep.camera, prep.local)
    assert ref.shape == (SIZE, SIZE, 3)
    np.testing.assert_allclose(px[..., :3], ref, rtol=1e-5, atol=1e-6)
    assert st["width"] == SIZE and st["height"] == SIZE
    assert st["rays_per_pixel"] == pytest.approx(rstats["shadow_rays"] / SIZE ** 2)
    assert (tmp_path / "out" / "frame.png").is_file()
    assert not (tmp_path / "out" / "frame.exr").exists()
    # a lit floor pixel is brighter than one in the block's shadow at the same distance
    lit = ref[floor_pixel(0.0, 0.85, SIZE)].mean()
    shadow = ref[floor_pixel(0.85, 0.0, SIZE)].mean()
    assert lit > 3.0 * shadow > 0, (lit, shadow)


def test_render_exr_file_is_linear_with_metadata(ext, room, tmp_path):
    imageio = ext_module("core.imageio")
    room.radiosity.write_exr = True
    assert bpy.ops.radiosity.solve_and_render() == {'FINISHED'}
    exr = tmp_path / "out" / "frame.exr"
    back = imageio.read_image(str(exr))
    px = image_pixels(bpy.data.images["Radiosity Render"])
    assert back.shape[:2] == (SIZE, SIZE)
    np.testing.assert_allclose(back[..., :3], px[..., :3], rtol=1e-3, atol=1e-6)
    bpy.utils.expose_bundled_modules()
    import OpenImageIO as oiio
    spec = oiio.ImageInput.open(str(exr)).spec()
    assert spec.getattribute("radiosity:method") == "F"
    assert int(spec.getattribute("radiosity:elements")) == stats(room)["elements"]


def test_render_after_camera_move_reuses_solution(ext, room):
    assert bpy.ops.radiosity.solve_and_render() == {'FINISHED'}
    first = stats(room)
    assert first["solution"] == "solved" and "solve" in first["seconds"]
    room.camera.location.x += 0.2
    assert bpy.ops.radiosity.render() == {'FINISHED'}
    second = stats(room)
    assert second["solution"] == "memory" and "solve" not in second["seconds"]
    assert second["solution_key"] == first["solution_key"]
    bpy.data.materials["White"].node_tree.nodes["Principled BSDF"].inputs[
        "Base Color"].default_value = (0.3, 0.3, 0.3, 1.0)
    assert bpy.ops.radiosity.render() == {'FINISHED'}
    third = stats(room)
    assert third["solution"] == "solved" and third["solution_key"] != first["solution_key"]


def test_reused_solution_takes_the_shading_normals_just_gathered(ext, room):
    """Smooth or flat shading does not change the global solution (it is not in the key), so
    toggling it reuses the solution from memory, and the render uses the new normals."""
    cache = ext_module("operators.cache")
    bpy.ops.mesh.primitive_uv_sphere_add(segments=16, ring_count=8, radius=0.2,
                                         location=(0.0, 0.0, 0.3))
    ball = bpy.context.active_object
    ball.data.materials.append(bpy.data.materials["White"])
    ball.data.shade_smooth()
    assert bpy.ops.radiosity.solve_and_render() == {'FINISHED'}
    first = stats(room)
    smooth = cache._memory[first["solution_key"]].scene.poly_vertex_normals
    assert smooth is not None
    ball.data.shade_flat()
    assert bpy.ops.radiosity.render() == {'FINISHED'}
    second = stats(room)
    assert second["solution"] == "memory" and second["solution_key"] == first["solution_key"]
    assert cache._memory[second["solution_key"]].scene.poly_vertex_normals is None


# ------------------------------------------------------------------------------ vertex bake
def test_bake_vertex_matches_core(ext, empty_scene, tmp_path):
    scene = build_room(SIZE, floor_cells=8)
    fast_settings(scene).method = 'D'
    local_pass = ext_module("core.local_pass")
    meshdata = ext_module("operators.meshdata")
    pipeline = ext_module("operators.pipeline")
    cache = ext_module("operators.cache")
    assert bpy.ops.radiosity.bake_vertex() == {'FINISHED'}
    floor = bpy.data.objects["Floor"].data
    attr = floor.color_attributes["Radiosity"]
    assert attr.domain == 'CORNER' and attr.data_type == 'FLOAT_COLOR'
    got = np.empty(len(floor.loops) * 4, np.float32)
    attr.data.foreach_get("color", got)
    got = got.reshape(-1, 4)
    assert np.all(got[:, 3] == 1.0)
    # the core at the same points
    prep = pipeline.prepare(bpy.context, scene, "bake_vertex")
    m = next(x for x in prep.meshes if x.object_name == "Floor")
    tri_poly = meshdata.triangle_polygons(prep.core_scene, m.tri_positions, m.tri_face_normals,
                                          "Floor")
    assert np.all(tri_poly >= 0)
    assert set(prep.core_scene.poly_object[tri_poly]) == {
        prep.core_scene.object_names.index("Floor")}
    pts, nrm, poly = meshdata.corner_points(m, tri_poly, prep.core_scene.size)
    sol, _ = cache.lookup(prep.key, prep.core_scene)
    ref = local_pass.shade_points(sol, pts, nrm, poly, prep.local)
    np.testing.assert_allclose(got[:, :3], ref.radiosity / np.pi, rtol=1e-5, atol=1e-7)
    # a corner in the block's shadow is darker than one as far from the light in the open
    co = m.corner_positions
    lum = got[:, :3].mean(axis=1)
    shadow = lum[np.argmin(np.linalg.norm(co - (0.75, 0.0, 0.0), axis=1))]
    lit = lum[np.argmin(np.linalg.norm(co - (0.0, 0.75, 0.0), axis=1))]
    assert lit > 3.0 * shadow > 0, (lit, shadow)
    assert "Radiosity" in bpy.data.objects["Block"].data.color_attributes


def test_bake_vertex_skips_topology_modifiers(ext, room):
    block = bpy.data.objects["Block"]
    block.modifiers.new("Subdivision", 'SUBSURF')
    assert bpy.ops.radiosity.bake_vertex() == {'FINISHED'}
    assert "Radiosity" not in block.data.color_attributes
    assert "Radiosity" in bpy.data.objects["Floor"].data.color_attributes
    assert any("Block" in w and "topology" in w for w in stats(room)["warnings"])


# ------------------------------------------------------------------------------ lightmaps
def test_bake_lightmaps_needs_a_uv_map_or_permission(ext, room):
    light = bpy.data.objects["Light"]                  # built without UVs
    light.radiosity_lightmap.enabled = True
    before = snapshot()
    with pytest.raises(RuntimeError, match="no lightmap UV map on Light"):
        bpy.ops.radiosity.bake_lightmaps()
    assert snapshot() == before
    light.radiosity_lightmap.resolution = 8
    assert bpy.ops.radiosity.bake_lightmaps(create_missing_uv=True) == {'FINISHED'}
    assert "Lightmap" in light.data.uv_layers
    assert light.radiosity_lightmap.uv_map == "Lightmap"
    assert light.radiosity_lightmap.image is not None


def test_bake_lightmaps_matches_core(ext, room, tmp_path):
    bake = ext_module("core.bake")
    imageio = ext_module("core.imageio")
    meshdata = ext_module("operators.meshdata")
    pipeline = ext_module("operators.pipeline")
    cache = ext_module("operators.cache")
    floor = bpy.data.objects["Floor"]
    floor.radiosity_lightmap.enabled = True
    floor.radiosity_lightmap.resolution = 32
    floor.radiosity_lightmap.uv_map = "UVMap"
    room.radiosity.lightmap_preview = True
    assert bpy.ops.radiosity.bake_lightmaps() == {'FINISHED'}
    path = tmp_path / "out" / "lightmaps" / "Floor.exr"
    assert path.is_file()
    img = floor.radiosity_lightmap.image
    assert img is not None and tuple(img.size) == (32, 32)
    got = imageio.read_image(str(path))[..., :3]
    prep = pipeline.prepare(bpy.context, room, "bake_lightmaps")
    m, res, margin = prep.lightmaps[0]
    tri_poly = meshdata.triangle_polygons(prep.core_scene, m.tri_positions, m.tri_face_normals,
                                          "Floor")
    sol, _ = cache.lookup(prep.key, prep.core_scene)
    ref = bake.bake_lightmap(sol, m.tri_uv, m.tri_positions, m.tri_corner_normals, tri_poly,
                             res, prep.local, margin=margin)
    np.testing.assert_allclose(got, ref, rtol=1e-3, atol=1e-5)
    # The gutter is dilated: every texel no triangle covers took its neighbours' value, so it
    # is lit (covered texels under the closed block are legitimately black).
    cov = bake.rasterize_uv(m.tri_uv, res).coverage
    assert got.min() >= 0 and np.all(got[~cov] > 0)
    node = floor.data.materials[0].node_tree.nodes.get("Radiosity Lightmap")
    assert node is not None and node.image == img


def test_failed_lightmap_bake_removes_the_uv_maps_it_created(ext, room):
    # No light in the scene (or a core part missing): the bake fails after Lightmap Pack made
    # a UV map, and that map is removed again, so the mesh is as it was.
    light = bpy.data.objects["Light"]
    bsdf = light.data.materials[0].node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Emission Strength"].default_value = 0.0
    light.radiosity_lightmap.enabled = True
    before = snapshot()
    with pytest.raises(RuntimeError) as e:
        bpy.ops.radiosity.bake_lightmaps(create_missing_uv=True)
    assert "Traceback" not in str(e.value)
    assert "Lightmap" not in light.data.uv_layers
    assert light.radiosity_lightmap.uv_map == ""
    assert snapshot() == before


def test_bake_lightmaps_extra_formats(ext, room, tmp_path):
    imageio = ext_module("core.imageio")
    floor = bpy.data.objects["Floor"]
    floor.radiosity_lightmap.enabled = True
    floor.radiosity_lightmap.resolution = 8
    room.radiosity.lightmap_hdr = True
    room.radiosity.lightmap_png = True
    assert bpy.ops.radiosity.bake_lightmaps() == {'FINISHED'}
    folder = tmp_path / "out" / "lightmaps"
    exr = imageio.read_image(str(folder / "Floor.exr"))[..., :3]
    hdr = imageio.read_image(str(folder / "Floor.hdr"))[..., :3]
    assert (folder / "Floor.png").is_file()
    # RGBE keeps 8 bits of mantissa: within 1 % of the EXR
    np.testing.assert_allclose(hdr, exr, rtol=0.01, atol=1e-6)


# ------------------------------------------------------------------------------ glue pieces
def test_triangle_to_polygon_map(ext, empty_scene):
    scene = build_room(SIZE, floor_cells=3)
    block = bpy.data.objects["Block"]
    block.location = (0.0, 0.0, 0.0)
    block.rotation_euler = (0.0, 0.0, 0.4)           # world transform must be applied
    block.scale = (1.0, -1.0, 1.0)                    # a mirror flips the winding
    meshdata = ext_module("operators.meshdata")
    pipeline = ext_module("operators.pipeline")
    gather = ext_module("operators.gather")
    core_scene, _ = gather.gather_scene(bpy.context, scene)
    normals, _ = core_scene.poly_normals_areas()
    dg = bpy.context.evaluated_depsgraph_get()
    for name in ("Floor", "Block", "Light"):
        m = meshdata.read_mesh(bpy.data.objects[name], dg,
                               uv_name=pipeline._active_uv(bpy.data.objects[name]))
        tri_poly = meshdata.triangle_polygons(core_scene, m.tri_positions, m.tri_face_normals,
                                              name)
        assert np.all(tri_poly >= 0), name
        obj = core_scene.poly_object[tri_poly]
        assert set(np.asarray(core_scene.object_names)[obj]) == {name}
        # same plane: the triangle's normal is the polygon's (up to the side)
        dots = np.abs(np.einsum("ij,ij->i", normals[tri_poly], m.tri_face_normals))
        np.testing.assert_allclose(dots, 1.0, atol=1e-6)
        # and the triangle's centroid lies on that polygon's plane
        c = m.tri_positions.mean(axis=1)
        v0 = core_scene.poly_vertices[tri_poly, 0]
        dist = np.abs(np.einsum("ij,ij->i", c - v0, normals[tri_poly]))
        assert dist.max() < 1e-9 * core_scene.size
        pts, nrm, poly = meshdata.corner_points(m, tri_poly, core_scene.size)
        assert len(pts) == len(m.corner_positions) and np.all(poly >= 0)
        shift = np.linalg.norm(pts - m.corner_positions, axis=1)
        assert shift.max() <= 1.01 * meshdata.CORNER_INSET_REL * core_scene.size
    # the mirrored block: its world face normals still point out of the box
    m = meshdata.read_mesh(block, dg)
    centre = np.array([0.5, 0.0, 0.2])
    from mathutils import Vector
    cw = np.array(block.matrix_world @ Vector(centre))
    out = np.einsum("ij,ij->i", m.tri_positions.mean(axis=1) - cw, m.tri_face_normals)
    assert np.all(out > 0)


def test_progress_maps_phases_onto_one_bar(ext):
    jobs = ext_module("operators.jobs")
    seen = []
    p = jobs.Progress([("solve", 3.0), ("render", 1.0)], sink=lambda f, s: seen.append((f, s)))
    p.phase("solve")("refine", 0.5)
    assert p.fraction == pytest.approx(0.375) and p.status == "solve: refine 50%"
    p.phase("solve")("iterate", 1.0)
    p.phase("render")("render", 0.5)
    assert p.fraction == pytest.approx(0.875)
    p.phase("solve")("late", 0.1)                   # never moves backwards
    assert p.fraction == pytest.approx(0.875)
    assert len(seen) == 4
    # a solution from the cache: the solve phase weighs nothing
    q = jobs.Progress([("solve", 0.0), ("render", 2.0)])
    q.phase("render")("render", 0.25)
    assert q.fraction == pytest.approx(0.25)


def test_job_runs_in_a_worker_thread_and_reports_errors(ext):
    jobs = ext_module("operators.jobs")
    main = threading.get_ident()

    def work(progress, cancel):
        progress.phase("solve")("x", 1.0)
        return threading.get_ident()

    j = jobs.Job(work, jobs.Progress([("solve", 1.0)])).start()
    assert jobs.current is j
    j.join(10)
    assert j.done and j.error is None and j.result != main and j.fraction == 1.0
    j.finish()
    assert jobs.current is None and not jobs.is_running()

    def fail(progress, cancel):
        raise ValueError("bad thing")

    j = jobs.Job(fail, jobs.Progress([("solve", 1.0)])).start()
    j.join(10)
    j.finish()
    assert isinstance(j.error, ValueError) and "bad thing" in j.error_traceback


class _Event:
    def __init__(self, type, value='NOTHING'):
        self.type, self.value = type, value


@pytest.fixture
def modal_ops(ext, monkeypatch):
    """Force the modal (GUI) path in the bpy module, which has no event loop: the operator
    starts its worker thread and returns RUNNING_MODAL; the test then plays the timer and Esc
    events into the captured operator's ``modal``."""
    base = ext_module("operators.base")
    captured = []

    def modal_ok(self, context):
        captured.append(self)
        return True

    monkeypatch.setattr(base.RadiosityJobOperator, "_modal_ok", modal_ok)
    return captured


def test_modal_solve_runs_in_worker_and_finishes(ext, room, modal_ops):
    jobs = ext_module("operators.jobs")
    wm = bpy.context.window_manager
    assert bpy.ops.radiosity.solve('INVOKE_DEFAULT') == {'RUNNING_MODAL'}
    op = modal_ops[-1]
    assert jobs.is_running() or jobs.current.done
    assert wm.radiosity_job.running
    assert not bpy.ops.radiosity.solve.poll()            # one job at a time
    assert op.modal(bpy.context, _Event('MOUSEMOVE')) == {'PASS_THROUGH'}
    jobs.current.join(120)
    assert room.radiosity.last_stats == ""               # nothing written before the end
    assert op.modal(bpy.context, _Event('TIMER')) == {'FINISHED'}
    assert stats(room)["solution"] == "solved"
    assert not wm.radiosity_job.running and jobs.current is None


def test_modal_esc_cancels_and_changes_nothing(ext, room, modal_ops, tmp_path):
    jobs = ext_module("operators.jobs")
    before = snapshot()
    assert bpy.ops.radiosity.solve('INVOKE_DEFAULT') == {'RUNNING_MODAL'}
    op = modal_ops[-1]
    assert op.modal(bpy.context, _Event('ESC', 'PRESS')) == {'RUNNING_MODAL'}
    jobs.current.join(120)
    assert op.modal(bpy.context, _Event('TIMER')) == {'CANCELLED'}
    assert snapshot() == before
    assert files_in(tmp_path / "out") == []
    assert not bpy.context.window_manager.radiosity_job.running and jobs.current is None
