"""The user's data is never lost or silently wrong: UV maps, attributes, images, files, linked
and hidden objects, Edit Mode, output folders, misleading messages (the 2026-12-22 review of the
Blender side). Each test states what a run must leave alone and what it must say."""
from __future__ import annotations

import contextlib
import io
import json
import os

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_conftest import build_room, ext_module, fast_settings  # noqa: E402

SIZE = 16


@pytest.fixture
def room(ext, empty_scene, tmp_path):
    scene = build_room(SIZE, floor_cells=2)
    s = fast_settings(scene)
    s.output_dir = str(tmp_path / "out") + os.sep
    s.write_exr = False
    return scene


def stats(scene):
    return json.loads(scene.radiosity.last_stats)


def uv_data(me, name):
    buf = np.empty(len(me.loops) * 2, np.float32)
    me.uv_layers[name].uv.foreach_get("vector", buf)
    return buf


def run_op(name, **kw):
    """bpy.ops.radiosity.<name>: (result set, error text or None)."""
    try:
        return getattr(bpy.ops.radiosity, name)(**kw), None
    except RuntimeError as e:          # an ERROR report
        return {'CANCELLED'}, str(e)


def lightmap_on(ob, resolution=16):
    ob.radiosity_lightmap.enabled = True
    ob.radiosity_lightmap.resolution = resolution


# ------------------------------------------------------------------------------ UV maps
def test_created_lightmap_uv_never_reuses_or_removes_the_users_map(room):
    floor = bpy.data.objects["Floor"]
    me = floor.data
    me.uv_layers["UVMap"].name = "Lightmap"              # the user's own lightmap UVs
    before = uv_data(me, "Lightmap")
    lightmap_on(floor)
    floor.radiosity_lightmap.uv_map = "LM_typo"          # names a map that does not exist
    bpy.data.objects["Light"].hide_render = True          # the bake fails: no light
    _, err = run_op("bake_lightmaps", create_missing_uv=True)
    assert err is not None and "no light" in err
    assert [u.name for u in me.uv_layers] == ["Lightmap"]          # the new map went again
    assert np.array_equal(uv_data(me, "Lightmap"), before)
    assert floor.radiosity_lightmap.uv_map == "LM_typo"           # setting restored

    bpy.data.objects["Light"].hide_render = False
    res, err = run_op("bake_lightmaps", create_missing_uv=True)
    assert res == {'FINISHED'}, err
    made = floor.radiosity_lightmap.uv_map
    assert made != "Lightmap" and made in me.uv_layers            # a new, uniquely named map
    assert np.array_equal(uv_data(me, "Lightmap"), before)        # the user's map untouched


def test_a_mesh_with_eight_uv_maps_gets_a_message_and_no_change(room):
    floor = bpy.data.objects["Floor"]
    me = floor.data
    for k in range(7):
        me.uv_layers.new(name=f"UV{k}")
    me.uv_layers.active = me.uv_layers["UV3"]
    before = {u.name: uv_data(me, u.name) for u in me.uv_layers}
    lightmap_on(floor)
    floor.radiosity_lightmap.uv_map = "Lightmap"
    _, err = run_op("bake_lightmaps", create_missing_uv=True)
    assert err is not None and "8 UV maps" in err and "Traceback" not in err
    assert [u.name for u in me.uv_layers] == list(before)
    assert me.uv_layers.active.name == "UV3"
    for name, data in before.items():
        assert np.array_equal(uv_data(me, name), data), name


def test_create_missing_uv_maps_is_not_remembered_between_clicks(ext):
    # Blender remembers an operator's last values unless SKIP_SAVE: a confirmed True would skip
    # the confirmation next time and unwrap new objects unasked.
    prop = bpy.ops.radiosity.bake_lightmaps.get_rna_type().properties["create_missing_uv"]
    assert prop.is_skip_save


# ------------------------------------------------------------------------------ files and images
def test_lightmap_files_are_one_per_object_whatever_the_names(room):
    floor, block = bpy.data.objects["Floor"], bpy.data.objects["Block"]
    floor.name, block.name = "Пол", "Стена"
    for ob in (floor, block):
        lightmap_on(ob)
    res, err = run_op("bake_lightmaps")
    assert res == {'FINISHED'}, err
    files = [os.path.basename(f) for f in stats(room)["files"]]
    assert files == ["Пол.exr", "Стена.exr"]
    assert floor.radiosity_lightmap.image != block.radiosity_lightmap.image

    wb = ext_module("operators.writeback")
    assert wb.unique_filenames(["Wall 1", "Wall_1", "A:B", "A_B", "wall 1", "a/b", ".."]) == [
        "Wall 1", "Wall_1", "A_B", "A_B_2", "wall 1_2", "a_b_3", "object"]
    assert wb.unique_filenames(["CON", "nul", "Com1", "aux.left", "Console"]) == [
        "CON_", "nul_", "Com1_", "aux.left_", "Console"]


def test_a_saved_render_image_is_kept_for_the_nodes_that_use_it(room, tmp_path):
    res, err = run_op("solve_and_render")
    assert res == {'FINISHED'}, err
    img = bpy.data.images["Radiosity Render"]
    img.filepath_raw = str(tmp_path / "mine.exr")
    img.file_format = 'OPEN_EXR'
    img.save()
    img.source = 'FILE'
    node = bpy.data.materials["White"].node_tree.nodes.new("ShaderNodeTexImage")
    node.image = img
    res, err = run_op("render")
    assert res == {'FINISHED'}, err
    assert node.image is not None and node.image.source == 'FILE'
    assert node.image.name == "Radiosity Render (saved)"
    assert bpy.data.images["Radiosity Render"].source == 'GENERATED'


def test_an_output_folder_that_cannot_be_made_fails_before_any_work(room, tmp_path):
    room.radiosity.write_exr = True
    res, err = run_op("solve_and_render")
    assert res == {'FINISHED'}, err
    before = np.array(bpy.data.images["Radiosity Render"].pixels[:])
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    room.radiosity.output_dir = str(blocker / "out") + os.sep
    room.radiosity.method = 'B'
    last = room.radiosity.last_stats
    _, err = run_op("render")
    assert err is not None and "output folder" in err and "Error" in err
    assert "Traceback" not in err and "NotADirectoryError" not in err
    assert np.array_equal(np.array(bpy.data.images["Radiosity Render"].pixels[:]), before)
    assert room.radiosity.last_stats == last


def test_the_output_folder_check_leaves_no_folder_behind(room, tmp_path):
    # prepare checks the folder; a run cancelled or failing after it must leave no trace
    room.radiosity.write_exr = True
    room.radiosity.output_dir = str(tmp_path / "new" / "deeper") + os.sep
    prep = ext_module("operators.pipeline").prepare(bpy.context, room, "render")
    assert prep.output_dir == str(tmp_path / "new" / "deeper")
    assert not (tmp_path / "new").exists()
    res, err = run_op("render")
    assert res == {'FINISHED'}, err
    assert (tmp_path / "new" / "deeper" / "render.exr").exists()


def test_bake_probe_rays_are_local_with_an_object_far_away(ext):
    # Two boards 0.3 m apart and a 1 cm quad 10 km away: each board's triangles must map to
    # their own polygon (the probe started 1 m above them, relative to the bounding box).
    Scene = ext_module("core.scene").Scene
    boards = np.array([[[0, 0, z], [1, 0, z], [1, 1, z], [0, 1, z]] for z in (0.0, 0.3)], float)
    far = np.array([[[1e4, 0, 0], [1e4, 0.01, 0], [1e4, 0.01, 0.01], [1e4, 0, 0.01]]], float)
    sc = Scene.from_polygons(np.concatenate([boards, far]), reflectance=0.5)
    tri = boards[:, [0, 1, 2]]                                        # one triangle per board
    up = np.tile([0.0, 0.0, 1.0], (2, 1))
    got = ext_module("operators.meshdata").triangle_polygons(sc, tri, up, None)
    assert got.tolist() == [0, 1]


# ------------------------------------------------------------------------------ what gets baked
def test_meshes_the_solution_never_saw_are_skipped_with_a_message(room):
    from blender_conftest import grid_quads, material, quad_object
    col = bpy.data.collections.new("Props")
    room.collection.children.link(col)
    prop = quad_object("Prop", grid_quads(1, half=0.3, z=0.2), material("Grey"))
    room.collection.objects.unlink(prop)
    col.objects.link(prop)
    col.hide_render = True
    res, err = run_op("bake_vertex")
    assert res == {'FINISHED'}, err
    st = stats(room)
    assert "Prop" not in st["objects"] and "Floor" in st["objects"]
    assert any(w.startswith("Prop: it is not rendered") for w in st["warnings"])
    assert prop.data.color_attributes.get("Radiosity") is None

    lightmap_on(prop)
    _, err = run_op("bake_lightmaps", create_missing_uv=True)
    assert err is not None and "no lightmap to bake" in err and "Prop: it is not rendered" in err
    assert prop.radiosity_lightmap.image is None


def test_a_skipped_lightmap_object_gets_no_uv_map_and_blocks_nothing(room):
    from blender_conftest import grid_quads, material, quad_object
    hidden = quad_object("Hidden", grid_quads(1, half=0.3, z=0.2), material("Grey"), uv=False)
    hidden.hide_render = True
    lightmap_on(hidden)
    lightmap_on(bpy.data.objects["Floor"])
    res, err = run_op("bake_lightmaps")                 # no UV map on Hidden: not a blocker
    assert res == {'FINISHED'}, err
    assert any(w.startswith("Hidden: it is not rendered") for w in stats(room)["warnings"])
    res, err = run_op("bake_lightmaps", create_missing_uv=True)
    assert res == {'FINISHED'}, err
    assert len(hidden.data.uv_layers) == 0                # not unwrapped for nothing
    assert hidden.radiosity_lightmap.image is None


def test_selected_only_with_no_mesh_selected_bakes_nothing(room):
    for ob in room.objects:
        ob.select_set(False)
    bpy.data.objects["Camera"].select_set(True)
    _, err = run_op("bake_vertex", selected_only=True)
    assert err is not None and "no mesh is selected" in err
    assert all(me.color_attributes.get("Radiosity") is None for me in bpy.data.meshes)


def test_a_mesh_in_edit_mode_when_the_bake_ends_is_skipped(room):
    pipeline, jobs = ext_module("operators.pipeline"), ext_module("operators.jobs")
    ctx = bpy.context
    prep = pipeline.prepare(ctx, room, "bake_vertex")
    res = jobs.run_sync(lambda p, c: pipeline.compute(prep, p, c),
                        jobs.Progress(pipeline.progress_weights(prep)))
    floor = bpy.data.objects["Floor"]
    ctx.view_layer.objects.active = floor
    floor.select_set(True)
    bpy.ops.object.mode_set(mode='EDIT')               # the user presses Tab meanwhile
    try:
        st = pipeline.apply(ctx, prep, res)           # what the modal operator does at the end
    finally:
        bpy.ops.object.mode_set(mode='OBJECT')
    assert any(w.startswith("Floor: in Edit Mode") for w in st["warnings"])
    assert floor.data.color_attributes.get("Radiosity") is None
    assert bpy.data.objects["Block"].data.color_attributes.get("Radiosity") is not None


def test_linked_objects_are_not_baked_into_data_that_would_not_be_saved(room, tmp_path):
    lib = str(tmp_path / "lib.blend")
    lightmap_on(bpy.data.objects["Floor"])
    bpy.ops.wm.save_as_mainfile(filepath=lib, copy=True)
    bpy.data.objects.remove(bpy.data.objects["Floor"])
    with bpy.data.libraries.load(lib, link=True) as (_, dst):
        dst.objects = ["Floor"]
    floor = dst.objects[0]
    bpy.context.scene.collection.objects.link(floor)
    res, err = run_op("bake_vertex")
    assert res == {'FINISHED'}, err
    st = stats(bpy.context.scene)
    assert any(w.startswith("Floor: it is linked") for w in st["warnings"])
    assert floor.data.color_attributes.get("Radiosity") is None
    _, err = run_op("bake_lightmaps")
    assert err is not None and "Floor: it is linked" in err
    assert floor.radiosity_lightmap.image is None


def test_a_non_colour_attribute_named_radiosity_is_left_alone(room):
    me = bpy.data.objects["Floor"].data
    user = me.attributes.new("Radiosity", 'FLOAT', 'POINT')
    user.data.foreach_set("value", np.arange(len(me.vertices), dtype=np.float32))
    for _ in range(2):
        res, err = run_op("bake_vertex")
        assert res == {'FINISHED'}, err
    assert [a.name for a in me.attributes if a.name.startswith("Radiosity")] == ["Radiosity"]
    vals = np.empty(len(me.vertices), np.float32)
    me.attributes["Radiosity"].data.foreach_get("value", vals)
    assert np.array_equal(vals, np.arange(len(me.vertices)))
    assert any("non-colour attribute 'Radiosity'" in w for w in stats(room)["warnings"])


# ------------------------------------------------------------------------------ messages
def test_a_lamp_of_zero_power_is_no_light(room):
    bpy.data.objects["Light"].hide_render = True
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", 'POINT'))
    lamp.data.energy = 0.0
    room.collection.objects.link(lamp)
    _, err = run_op("solve_and_render")
    assert err is not None and "no light" in err


def test_an_unsupported_camera_is_named_not_called_missing(room):
    bpy.data.objects["Camera"].data.type = 'PANO'
    _, err = run_op("solve_and_render")
    assert err is not None and "pano" in err and "no camera" not in err


def test_a_reused_solution_does_not_repeat_old_gather_warnings(room):
    from blender_conftest import material
    # a node group the gather cannot read: approximated as the default diffuse (0.8 grey) with
    # a warning; then replaced by a plain 0.8 grey, which keys the same solution
    group = bpy.data.node_groups.new("Grp", "ShaderNodeTree")
    group.interface.new_socket("Shader", in_out="OUTPUT", socket_type="NodeSocketShader")
    out = group.nodes.new("NodeGroupOutput")
    diffuse = group.nodes.new("ShaderNodeBsdfDiffuse")
    group.links.new(diffuse.outputs[0], out.inputs[0])
    old = material("OldGroupMat")
    nt = old.node_tree
    node = nt.nodes.new("ShaderNodeGroup")
    node.node_tree = group
    nt.links.new(node.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    floor = bpy.data.objects["Floor"].data
    floor.materials.clear()
    floor.materials.append(old)
    res, err = run_op("solve")
    assert res == {'FINISHED'}, err
    assert any("OldGroupMat" in w for w in stats(room)["warnings"])
    floor.materials.clear()
    floor.materials.append(material("Fixed", (0.8, 0.8, 0.8)))
    bpy.data.materials.remove(old)
    res, err = run_op("solve")
    assert res == {'FINISHED'}, err
    st = stats(room)
    assert st["solution"] == "memory"                    # the same solution, reused
    assert not any("OldGroupMat" in w for w in st["warnings"])


def test_lightmap_uvs_that_overlap_are_reported(room):
    floor = bpy.data.objects["Floor"]
    me = floor.data
    uv = me.uv_layers["UVMap"]
    square = np.tile(np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]], np.float32),
                     (len(me.polygons), 1))
    uv.uv.foreach_set("vector", square.ravel())          # every face on the same square
    lightmap_on(floor)
    res, err = run_op("bake_lightmaps")
    assert res == {'FINISHED'}, err
    assert any(w.startswith("Floor: its lightmap UV map overlaps") for w in stats(room)["warnings"])
    bpy.data.objects["Block"].radiosity_lightmap.enabled = True
    bpy.data.objects["Block"].radiosity_lightmap.resolution = 16
    floor.radiosity_lightmap.enabled = False
    res, err = run_op("bake_lightmaps")
    assert res == {'FINISHED'}, err
    assert not any("overlaps" in w for w in stats(room)["warnings"])


def test_cli_rejects_unknown_objects_and_a_save_it_would_not_do(room, tmp_path):
    path = str(tmp_path / "room.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    main = ext_module("operators.cli").main

    def call(*argv):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(list(argv))
        return rc, err.getvalue()

    rc, err = call("bake-vertex", "--objects", "Floor", "Nope")
    assert rc == 1 and "no object named Nope" in err
    assert bpy.data.objects["Floor"].data.color_attributes.get("Radiosity") is None
    rc, err = call("render", "--save", "--output", str(tmp_path / "o"))
    assert rc == 2 and "--save is for bake" in err
    assert not (tmp_path / "o").exists()
