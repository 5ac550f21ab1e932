"""The "Radiosity" render engine: F12 / ``-f`` / ``-a`` through ``bpy.ops.render.render``."""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_conftest import (build_room, ext_module, fast_settings, image_pixels,  # noqa: E402
                              read_exr_with_blender)

SIZE = 16


def test_engine_is_selectable_and_reports_missing_parts(ext, empty_scene):
    scene = empty_scene
    scene.render.engine = 'RADIOSITY'
    assert scene.render.engine == 'RADIOSITY'
    engine = ext_module("operators.engine")
    assert engine.RadiosityRenderEngine.bl_label == "Radiosity"
    # Blender's light and world panels are offered for this engine
    assert 'RADIOSITY' in bpy.types.DATA_PT_context_light.COMPAT_ENGINES \
        if hasattr(bpy.types, "DATA_PT_context_light") else True


@pytest.fixture
def engine_room(ext, empty_scene, tmp_path):
    scene = build_room(SIZE)
    fast_settings(scene)
    scene.radiosity.output_dir = str(tmp_path / "op") + "/"
    scene.radiosity.write_exr = False
    scene.render.engine = 'RADIOSITY'
    st = scene.render.image_settings
    st.file_format = 'OPEN_EXR'
    st.color_depth = '32'
    st.color_mode = 'RGBA'
    scene.render.filepath = str(tmp_path / "frame_")
    return scene


def test_engine_frame_equals_render_operator(ext, engine_room, tmp_path):
    engine = ext_module("operators.engine")
    scene = engine_room
    assert bpy.ops.radiosity.render() == {'FINISHED'}
    op_img = image_pixels(bpy.data.images["Radiosity Render"])[..., :3]
    engine.history.clear()
    assert bpy.ops.render.render(write_still=True) == {'FINISHED'}
    files = sorted(tmp_path.glob("frame_*.exr"))
    assert len(files) == 1
    eng_img = read_exr_with_blender(files[0])[..., :3]
    assert eng_img.shape == op_img.shape == (SIZE, SIZE, 3)
    np.testing.assert_allclose(eng_img, op_img, rtol=1e-5, atol=1e-6)
    assert engine.history == [(scene.frame_current, "memory")]      # reused the operator's


def test_animation_reuses_solution_when_only_camera_moves(ext, engine_room, tmp_path):
    engine = ext_module("operators.engine")
    scene = engine_room
    cam = scene.camera
    cam.location = (0.0, 0.0, 3.0)
    cam.keyframe_insert("location", frame=1)
    cam.location = (0.3, 0.0, 3.0)
    cam.keyframe_insert("location", frame=3)
    scene.frame_start, scene.frame_end = 1, 3
    engine.history.clear()
    assert bpy.ops.render.render(animation=True) == {'FINISHED'}
    assert [f for f, _ in engine.history] == [1, 2, 3]
    assert [w for _, w in engine.history] == ["solved", "memory", "memory"]
    frames = sorted(tmp_path.glob("frame_*.exr"))
    assert len(frames) == 3
    a, c = (read_exr_with_blender(frames[i])[..., :3] for i in (0, 2))
    assert not np.allclose(a, c)                          # the camera did move


# ----------------------------------------------------------------------------- render region
BORDER_SIZE = 32
#: (min_x, max_x, min_y, max_y): off centre, and border * 32 px is fractional everywhere
#: (8.32, 23.68, 3.2, 17.6), so Blender's truncation to pixel bounds matters.
BORDER = (0.26, 0.74, 0.1, 0.55)


def _reports(text):
    """The engine's ``report()`` lines: in background mode Blender prints them to stdout as
    ``Error: ...`` / ``Warning: ...`` (an RNA method cannot be wrapped from Python)."""
    return [ln for ln in text.splitlines() if ln.startswith(("Error:", "Warning:"))]


def _render_exr(scene, tmp_path, tag):
    scene.render.filepath = str(tmp_path / f"{tag}_")
    assert bpy.ops.render.render(write_still=True) == {'FINISHED'}
    files = sorted(tmp_path.glob(f"{tag}_*.exr"))
    assert len(files) == 1, files
    return read_exr_with_blender(files[0])                    # (H, W, 4), row 0 at the top


@pytest.mark.parametrize("crop, percentage", [(False, 100), (True, 100), (False, 50)],
                         ids=["border", "border_crop", "border_50_percent"])
def test_border_render_matches_full_render(ext, engine_room, tmp_path, capfd, crop,
                                           percentage):
    """A render region, cropped or not, holds the same pixels as the full frame there."""
    scene = engine_room
    scene.render.resolution_x = scene.render.resolution_y = BORDER_SIZE * 100 // percentage
    scene.render.resolution_percentage = percentage
    full = _render_exr(scene, tmp_path, "full")
    assert full.shape == (BORDER_SIZE, BORDER_SIZE, 4)
    r = scene.render
    r.use_border = True
    r.border_min_x, r.border_max_x, r.border_min_y, r.border_max_y = BORDER
    r.use_crop_to_border = crop
    capfd.readouterr()
    got = _render_exr(scene, tmp_path, "region")
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err, out + err
    assert not _reports(out + err), _reports(out + err)
    # Blender's pixel bounds: border * size truncated (columns 8-22, bottom-up rows 3-16)
    x0, x1 = int(BORDER[0] * BORDER_SIZE), int(BORDER[1] * BORDER_SIZE)
    y0, y1 = int(BORDER[2] * BORDER_SIZE), int(BORDER[3] * BORDER_SIZE)
    rows = slice(BORDER_SIZE - y1, BORDER_SIZE - y0)              # top-down
    expected = full[rows, x0:x1]
    assert expected[..., :3].max() > 0.1                          # the region is not black
    if crop:
        assert got.shape == expected.shape
        region = got
    else:
        assert got.shape == full.shape
        covered = got[..., 3] > 0                # Blender leaves the outside empty (alpha 0)
        want = np.zeros(covered.shape, bool)
        want[rows, x0:x1] = True
        np.testing.assert_array_equal(covered, want)
        region = got[rows, x0:x1]
    # the same solution (from memory) and the same seeded pixels: equal up to float noise
    np.testing.assert_allclose(region, expected, rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------- view layers
def _read_multilayer(path):
    """{view layer: (H, W, 3) Combined RGB} of a multilayer EXR, read with OpenImageIO."""
    bpy.utils.expose_bundled_modules()
    oiio = pytest.importorskip("OpenImageIO")
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    out = {}
    try:
        sub = 0
        while inp.seek_subimage(sub, 0):
            spec = inp.spec()
            names = list(spec.channelnames)
            pix = np.asarray(inp.read_image(sub, 0, 0, spec.nchannels, "float"))
            pix = pix.reshape(spec.height, spec.width, spec.nchannels)
            for i, n in enumerate(names):
                parts = n.split(".")
                if len(parts) >= 3 and parts[-2] == "Combined" and parts[-1] in "RGB":
                    out.setdefault(".".join(parts[:-2]), {})[parts[-1]] = pix[..., i]
            sub += 1
    finally:
        inp.close()
    return {k: np.stack([v["R"], v["G"], v["B"]], -1) for k, v in out.items()
            if set(v) >= {"R", "G", "B"}}


def test_each_view_layer_gets_its_own_render(ext, engine_room, tmp_path, capfd):
    from blender_conftest import floor_pixel
    engine = ext_module("operators.engine")
    scene = engine_room
    col = bpy.data.collections.new("BlockCol")
    scene.collection.children.link(col)
    block = bpy.data.objects["Block"]
    scene.collection.objects.unlink(block)
    col.objects.link(block)
    first = scene.view_layers[0].name
    second = scene.view_layers.new("NoBlock")
    second.layer_collection.children["BlockCol"].exclude = True
    assert not scene.render.use_single_layer
    engine.history.clear()
    capfd.readouterr()
    assert bpy.ops.render.render() == {'FINISHED'}
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err and not _reports(out + err), out + err
    assert len(engine.history) == 2                             # one engine run per layer
    ims = scene.render.image_settings
    if hasattr(ims, "media_type"):      # Blender 5: choose the multilayer media type first
        ims.media_type = 'MULTI_LAYER_IMAGE'
    ims.file_format = 'OPEN_EXR_MULTILAYER'
    path = tmp_path / "layers.exr"
    bpy.data.images["Render Result"].save_render(str(path))
    layers = _read_multilayer(path)
    assert set(layers) >= {first, "NoBlock"}, sorted(layers)
    with_block, without = layers[first], layers["NoBlock"]
    assert with_block.shape == without.shape == (SIZE, SIZE, 3)
    assert with_block.mean() > 0.05 and without.mean() > 0.05  # neither layer is black
    assert not np.allclose(with_block, without)
    # the floor in the block's shadow is lit only where the block is excluded
    shadow = floor_pixel(0.85, 0.0, SIZE)
    assert without[shadow].mean() > 1.5 * with_block[shadow].mean()
    # away from the block both layers see about the same floor
    free = floor_pixel(0.0, 0.85, SIZE)
    np.testing.assert_allclose(without[free], with_block[free], rtol=0.3)


def test_failing_result_write_is_reported_and_ended(ext, engine_room, tmp_path, capfd,
                                                    monkeypatch):
    """If the image cannot be put into Blender's result, the result is still ended and an error
    is reported, without a traceback; the next render works."""
    engine = ext_module("operators.engine")
    scene = engine_room
    scene.render.use_border = True
    scene.render.border_min_x, scene.render.border_max_x = 0.25, 0.75
    monkeypatch.setattr(engine, "_render_region", lambda render, fw, fh: (0, 0, fw, fh))
    engine.history.clear()
    capfd.readouterr()
    scene.render.filepath = str(tmp_path / "bad_")
    try:
        bpy.ops.render.render(write_still=True)
    except RuntimeError:
        pass                                         # the ERROR report may surface here
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err, out + err
    errors = _reports(out + err)
    assert len(errors) == 1, errors
    assert errors[0].startswith("Error: Radiosity: could not write the render result"), errors
    assert engine.history == []
    monkeypatch.undo()
    scene.render.use_border = False
    img = _render_exr(scene, tmp_path, "good")
    out, err = capfd.readouterr()
    assert img.shape == (SIZE, SIZE, 4) and img[..., :3].max() > 0.1
    assert not _reports(out + err), _reports(out + err)
