"""Blender's *Render > Performance > Threads* drives the core's ``threads`` (issue 30): from the
panel's settings, the CLI's ``--threads`` and the render engine, down to the threads the local
pass and the renderer hand their work to."""
from __future__ import annotations

import json

import pytest

bpy = pytest.importorskip("bpy")

from blender_conftest import ext_module, room_writing_to  # noqa: E402

SIZE = 16


@pytest.fixture
def room(ext, empty_scene, tmp_path):
    return room_writing_to(tmp_path, SIZE)


@pytest.fixture
def handed_out(monkeypatch):
    """The thread counts the local pass and the renderer hand their work to (their
    ``in_order`` calls), as (module, threads) in call order. (The local pass's form-factor
    fits take fewer threads when they are few: at most one part per 4096 fits.)"""
    calls = []
    # the local pass hands out work in its driver (the chunks) and its fits
    for name in ("core.local_pass.shading", "core.local_pass.fits", "core.render"):
        mod = ext_module(name)
        real = mod.in_order

        def spy(work, count, threads, _real=real, _name=name.split(".")[1]):
            calls.append((_name, threads))
            return _real(work, count, threads)

        monkeypatch.setattr(mod, "in_order", spy)
    return calls


def fixed_threads(scene, n):
    scene.render.threads_mode = 'FIXED'
    scene.render.threads = n


def on_threads(calls, n, modules=("local_pass", "render")):
    """Both modules handed out work, the shading and the camera rays on ``n`` threads, and
    nothing on more."""
    assert {m for m, _ in calls} == set(modules), calls
    for m in modules:
        assert (m, n) in calls, calls
    assert max(t for _, t in calls) == n, calls
    assert all(t == n for m, t in calls if m == "render"), calls


def test_performance_setting_reaches_both_passes_settings(ext, room):
    pipeline = ext_module("operators.pipeline")
    room.render.threads_mode = 'AUTO'
    prep = pipeline.prepare(bpy.context, room, "render")
    # Auto-Detect: what Blender renders with (the cores, or blender -t N)
    auto = room.render.threads
    assert auto >= 1
    assert (prep.solver.threads, prep.local.threads) == (auto, auto)
    fixed_threads(room, 3)
    prep = pipeline.prepare(bpy.context, room, "render")
    assert (prep.solver.threads, prep.local.threads) == (3, 3)
    # the CLI's --threads overrides it for one run
    prep = pipeline.prepare(bpy.context, room, "render", overrides={"threads": 2})
    assert (prep.solver.threads, prep.local.threads) == (2, 2)
    # the thread count is not part of the solution's key (it changes no result)
    fixed_threads(room, 1)
    assert pipeline.prepare(bpy.context, room, "solve").key == \
        pipeline.prepare(bpy.context, room, "solve", overrides={"threads": 2}).key


def test_render_runs_on_the_performance_threads(ext, room, handed_out):
    pipeline = ext_module("operators.pipeline")
    fixed_threads(room, 3)
    stats = pipeline.run(bpy.context, room, "render")
    assert stats["threads"] == 3
    assert json.loads(room.radiosity.last_stats)["threads"] == 3
    on_threads(handed_out, 3)
    handed_out.clear()
    room.render.threads_mode = 'AUTO'
    pipeline.run(bpy.context, room, "render")
    on_threads(handed_out, room.render.threads)


def test_bake_vertex_runs_on_the_performance_threads(ext, room, handed_out):
    pipeline = ext_module("operators.pipeline")
    fixed_threads(room, 2)
    pipeline.run(bpy.context, room, "bake_vertex", objects=["Floor"])
    on_threads(handed_out, 2, modules=("local_pass",))


def test_engine_renders_on_the_performance_threads(ext, room, handed_out, tmp_path):
    room.render.engine = 'RADIOSITY'
    room.render.filepath = str(tmp_path / "frame_")
    fixed_threads(room, 3)
    assert bpy.ops.render.render(write_still=False) == {'FINISHED'}
    on_threads(handed_out, 3)
    assert ext_module("operators.engine").last_stats["threads"] == 3


def test_cli_threads_option(ext, room, handed_out, tmp_path, capsys):
    cli = ext_module("operators.cli")
    a = cli.build_parser().parse_args(["render", "--threads", "2"])
    assert cli._overrides(a)["threads"] == 2
    assert "threads" not in cli._overrides(cli.build_parser().parse_args(["render"]))
    assert "--threads" in cli.build_parser().format_help()
    fixed_threads(room, 1)
    out_dir = tmp_path / "cli"
    assert cli.main(["render", "--threads", "2", "--output", str(out_dir), "--no-exr"]) == 0
    on_threads(handed_out, 2)
    capsys.readouterr()
    for bad, why in (("-1", "must be 0 (one per core) or more, got -1"),
                     ("many", "invalid int value: 'many'")):
        assert cli.main(["render", "--threads", bad]) == 2
        err = capsys.readouterr().err
        assert f"argument --threads: {why}" in err and "Traceback" not in err
