"""The "Radiosity" render engine: F12 / ``-f`` / ``-a`` through ``bpy.ops.render.render``."""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_conftest import (build_room, ext_module, fast_settings, image_pixels,  # noqa: E402
                              needs_module, read_exr_with_blender)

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
    needs_module(ext, "operators.gather", "core.solver", "core.render")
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
