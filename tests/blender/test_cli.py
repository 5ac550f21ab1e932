"""The ``radiosity`` command (``blender -b f.blend -c radiosity ...``), called with argv lists:
the bpy module has no ``-c``, so the registered callback is invoked directly."""
from __future__ import annotations

import os

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_conftest import build_room, ext_module, fast_settings, image_pixels  # noqa: E402


@pytest.fixture
def cli(ext):
    mod = ext_module("operators.cli")
    assert mod._handles, "the command is registered"
    return mod.main


@pytest.fixture
def saved_room(ext, empty_scene, tmp_path):
    scene = build_room(16, floor_cells=2)
    fast_settings(scene)
    bpy.data.objects["Floor"].radiosity_lightmap.enabled = True
    bpy.data.objects["Floor"].radiosity_lightmap.resolution = 16
    path = tmp_path / "room.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))       # as `blender -b room.blend`
    return path


def test_help_lists_commands_and_options(cli, capsys):
    assert cli(["--help"]) == 0
    out = capsys.readouterr().out
    for word in ("solve", "render", "bake-vertex", "bake-lightmaps", "--method", "--rays",
                 "--ray-allocation", "--output", "--png", "--create-uv", "--save"):
        assert word in out
    assert cli(["render", "--help"]) == 0
    mod = ext_module("operators.cli")
    a = mod.build_parser().parse_args(["render", "--ray-allocation", "uncertainty"])
    assert mod._overrides(a)["ray_allocation"] == "uncertainty"
    assert "ray_allocation" not in mod._overrides(mod.build_parser().parse_args(["render"]))


def test_bad_usage_exits_2_with_message(cli, capsys):
    assert cli([]) == 2
    assert cli(["paint"]) == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'paint'" in err
    assert cli(["render", "--bogus"]) == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err
    assert cli(["render", "--rays", "many"]) == 2
    assert "invalid int value" in capsys.readouterr().err


def test_unknown_scene_exits_2(cli, saved_room, capsys):
    assert cli(["solve", "--scene", "Nope"]) == 2
    assert "no scene named 'Nope'" in capsys.readouterr().err


def test_bad_input_exits_1_with_message(cli, ext, empty_scene, capsys):
    assert cli(["solve"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("radiosity: error: ") and "Traceback" not in err


def test_negative_seed_exits_2_naming_the_option(cli, ext, saved_room, capsys):
    assert cli(["render", "--seed", "-1"]) == 2
    err = capsys.readouterr().err
    assert "argument --seed: must be 0 or more, got -1" in err and "Traceback" not in err


@pytest.mark.parametrize("args, said", [
    (["--rays", "-5"], "argument --rays: must be 1 or more, got -5"),
    (["--spp", "0"], "argument --spp: must be 1 or more, got 0"),
    (["--visibility-rays", "0"], "argument --visibility-rays: must be 1 or more, got 0"),
    (["--refine-tolerance", "0"], "argument --refine-tolerance: must be a number above 0, got 0"),
    (["--memory-budget-mb", "nan"], "argument --memory-budget-mb: must be a number above 0"),
    (["--lightmap-resolution", "x"], "argument --lightmap-resolution: invalid int value: 'x'"),
])
def test_a_bad_number_is_answered_with_the_option_that_takes_it(cli, args, said, capsys):
    assert cli(["render", *args]) == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err


def test_output_may_name_the_image_file(cli):
    mod = ext_module("operators.cli")
    ov = mod._overrides(mod.build_parser().parse_args(["render", "--output", "out/shot.png"]))
    assert (ov["output_dir"], ov["output_name"]) == ("out", "shot")
    assert ov["write_png"] and not ov["write_exr"]
    ov = mod._overrides(mod.build_parser().parse_args(["render", "--output", "shot.EXR"]))
    assert (ov["output_dir"], ov["output_name"], ov["write_exr"], ov["write_png"]) == \
        (".", "shot", True, False)
    ov = mod._overrides(mod.build_parser().parse_args(["render", "--output", "out/frames"]))
    assert ov["output_dir"] == "out/frames" and "output_name" not in ov


def test_a_bake_given_an_image_file_as_output_asks_for_a_folder(cli, capsys):
    assert cli(["bake-lightmaps", "--output", "maps.png"]) == 2
    assert "give --output a folder" in capsys.readouterr().err


def test_solve(cli, ext, saved_room, capsys):
    cache = ext_module("operators.cache")
    assert cli(["solve", "--visibility-rays", "2"]) == 0
    out = capsys.readouterr().out
    assert "solved now" in out and "surface elements" in out and " MB)" in out
    assert len([f for f in os.listdir(cache.cache_dir()) if f.startswith("solution_")]) == 1
    # --refine-for reaches the solver: the whole scene is another solution than the camera's
    assert cli(["solve", "--visibility-rays", "2", "--refine-for", "scene"]) == 0
    assert "solved now" in capsys.readouterr().out
    assert len([f for f in os.listdir(cache.cache_dir()) if f.startswith("solution_")]) == 2
    assert cli(["solve", "--refine-for", "view"]) == 2
    assert "invalid choice: 'view'" in capsys.readouterr().err


def test_render_writes_png(cli, ext, saved_room, tmp_path, capsys):
    out_dir = tmp_path / "cli_png"
    assert cli(["render", "--output", str(out_dir), "--no-exr", "--png", "--spp", "2"]) == 0
    out = capsys.readouterr().out
    assert f"wrote {out_dir / 'render.png'}" in out
    img = bpy.data.images.load(str(out_dir / "render.png"))
    assert tuple(img.size) == (16, 16)
    assert image_pixels(img)[..., :3].max() > 0


def test_render_writes_files(cli, ext, saved_room, tmp_path, capsys):
    imageio = ext_module("core.imageio")
    out_dir = tmp_path / "cli_out"
    assert cli(["render", "--output", str(out_dir), "--name", "shot", "--png",
                "--method", "D", "--rays", "2"]) == 0
    out = capsys.readouterr().out
    assert f"wrote {out_dir / 'shot.exr'}" in out and "%" in out      # progress lines
    img = imageio.read_image(str(out_dir / "shot.exr"))
    assert img.shape[:2] == (16, 16) and np.all(np.isfinite(img)) and img.max() > 0
    assert (out_dir / "shot.png").is_file()


def test_bake_vertex_saves_attribute(cli, ext, saved_room, capsys):
    assert cli(["bake-vertex", "--objects", "Floor", "--save"]) == 0
    bpy.ops.wm.open_mainfile(filepath=str(saved_room))
    floor = bpy.data.objects["Floor"].data
    attr = floor.color_attributes.get("Radiosity")
    assert attr is not None and attr.domain == 'CORNER'
    vals = np.empty(len(floor.loops) * 4, np.float32)
    attr.data.foreach_get("color", vals)
    assert np.all(vals.reshape(-1, 4)[:, :3] > 0)
    assert "Radiosity" not in bpy.data.objects["Block"].data.color_attributes


def test_bake_lightmaps_writes_exr(cli, ext, saved_room, tmp_path, capsys):
    imageio = ext_module("core.imageio")
    out_dir = tmp_path / "lm"
    assert cli(["bake-lightmaps", "--output", str(out_dir), "--lightmap-resolution", "8"]) == 0
    lm = imageio.read_image(str(out_dir / "lightmaps" / "Floor.exr"))
    # Mostly lit; texels under the closed block are black for real.
    assert lm.shape[:2] == (8, 8) and lm.min() >= 0 and np.mean(lm[..., 0] > 0) > 0.8
    # an object without UVs needs --create-uv
    bpy.data.objects["Light"].radiosity_lightmap.enabled = True
    assert cli(["bake-lightmaps", "--output", str(out_dir), "--lightmap-resolution", "8"]) == 1
    assert "no lightmap UV map on Light" in capsys.readouterr().err
    assert cli(["bake-lightmaps", "--output", str(out_dir), "--lightmap-resolution", "8",
                "--create-uv"]) == 0
    assert (out_dir / "lightmaps" / "Light.exr").is_file()


def test_an_image_path_that_is_a_folder_is_refused_before_any_work(cli, saved_room, tmp_path,
                                                                    capsys):
    (tmp_path / "shot.png").mkdir()
    assert cli(["render", "--output", str(tmp_path / "shot.png")]) == 1
    captured = capsys.readouterr()
    assert "a folder has that name" in captured.err and "Traceback" not in captured.err
    assert "refine" not in captured.out                    # refused before the solve


def test_a_warning_found_while_gathering_is_printed_once(cli, saved_room, capsys):
    """Gathering prints each warning as it finds it; the end of the run prints only the
    warnings found after that (the run's statistics keep them all)."""
    import bpy
    data = bpy.data.lights.new("Flat", 'AREA')
    data.size = 0.0
    ob = bpy.data.objects.new("Flat", data)
    ob.location = (0.0, 0.0, 1.0)
    bpy.context.scene.collection.objects.link(ob)
    assert cli(["solve", "--visibility-rays", "2", "--no-cache"]) == 0
    out = capsys.readouterr().out
    assert out.count("area light 'Flat' has zero size: skipped") == 1, out
    st = bpy.context.scene.radiosity.stats()
    assert any("zero size" in w for w in st["warnings"])       # the Last Run panel lists it


def test_a_lightmap_bake_with_nothing_enabled_names_both_options_before_gathering(
        cli, saved_room, capsys):
    """The README's command on a scene where no object has Bake Lightmap enabled: the error
    says what to enable and names --objects and --all, before anything is gathered."""
    bpy.data.objects["Floor"].radiosity_lightmap.enabled = False
    assert cli(["bake-lightmaps", "--create-uv", "--save"]) == 1
    captured = capsys.readouterr()
    err = captured.err
    assert "no object has a lightmap enabled" in err and "Bake Lightmap" in err, err
    assert "--objects NAME" in err and "--all" in err and "Traceback" not in err
    assert "%" not in captured.out                    # no progress line: nothing gathered
    assert "created UV map" not in captured.out


def test_bake_lightmaps_all_takes_every_rendered_mesh(cli, saved_room, tmp_path, capsys):
    """--all bakes every mesh the render sees, enabled or not (--create-uv gives the emitter,
    which has no UV map, one); the statistics count the texels shaded, not the gutter."""
    bpy.data.objects["Floor"].radiosity_lightmap.enabled = False
    out_dir = tmp_path / "lm"
    assert cli(["bake-lightmaps", "--all", "--create-uv", "--output", str(out_dir),
                "--lightmap-resolution", "16"]) == 0
    out = capsys.readouterr().out
    for name in ("Floor", "Block", "Light"):
        assert (out_dir / "lightmaps" / f"{name}.exr").is_file(), name
    assert "created UV map 'Lightmap' on Light" in out
    st = bpy.context.scene.radiosity.stats()
    assert st["texels"] == 3 * 16 * 16
    assert 0 < st["points"] < st["texels"], st            # islands, not the gutter between
    assert f"{st['points']:,} texels shaded" in out
    assert cli(["bake-lightmaps", "--all", "--objects", "Floor"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err
    assert cli(["render", "--all"]) == 2
    assert "--all is for bake-vertex and bake-lightmaps" in capsys.readouterr().err


def test_a_failed_bake_removes_the_uv_maps_it_created(cli, saved_room, tmp_path, capsys):
    bpy.data.objects["Light"].radiosity_lightmap.enabled = True
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert cli(["bake-lightmaps", "--create-uv", "--output", str(blocker / "lm")]) == 1
    captured = capsys.readouterr()
    assert "cannot create the output folder" in captured.err, captured.err
    assert "removed UV map 'Lightmap' from Light again" in captured.out
    light = bpy.data.objects["Light"]
    assert len(light.data.uv_layers) == 0
    assert light.radiosity_lightmap.uv_map == ""


def test_bake_vertex_without_save_says_how_to_keep_it(cli, saved_room, capsys):
    assert cli(["bake-vertex", "--objects", "Floor"]) == 0
    out = capsys.readouterr().out
    assert "nothing was written to disk" in out and "add --save" in out


def test_saved_lightmaps_are_referenced_relative_to_the_blend(cli, saved_room, capsys):
    out_dir = saved_room.parent / "baked"
    assert cli(["bake-lightmaps", "--output", str(out_dir), "--lightmap-resolution", "8",
                "--save"]) == 0
    bpy.ops.wm.open_mainfile(filepath=str(saved_room))
    img = bpy.data.objects["Floor"].radiosity_lightmap.image
    assert img is not None and img.filepath == "//baked/lightmaps/Floor.exr", img.filepath
    assert os.path.isfile(bpy.path.abspath(img.filepath))
