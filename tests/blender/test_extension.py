"""The package installed as a real extension: registration, panels, operators, re-registration."""
from __future__ import annotations

import dataclasses
import os
import sys

import pytest

bpy = pytest.importorskip("bpy")
import addon_utils  # noqa: E402

from blender_conftest import PACKAGE, ext_module  # noqa: E402

PANELS = ("RADIOSITY_PT_render", "RADIOSITY_PT_render_solver", "RADIOSITY_PT_render_output",
          "RADIOSITY_PT_render_stats", "RADIOSITY_PT_view3d", "RADIOSITY_PT_object_lightmap")
OPERATORS = ("solve", "render", "solve_and_render", "bake_vertex", "bake_lightmaps",
             "clear_solution", "cancel")


def _registered_operator(name):
    try:
        getattr(bpy.ops.radiosity, name).get_rna_type()
        return True
    except (KeyError, AttributeError):
        return False


def _engine_selectable():
    r = bpy.context.scene.render
    old = r.engine
    try:
        r.engine = 'RADIOSITY'
        return r.engine == 'RADIOSITY'
    except TypeError:
        return False
    finally:
        r.engine = old


def test_installed_as_extension(ext):
    assert ext.__name__ == PACKAGE
    assert ext.__file__.endswith(os.path.join("radiosity", "__init__.py"))
    assert PACKAGE in bpy.context.preferences.addons
    # relative imports: the core the operators use lives inside the extension package
    assert ext_module("operators.pipeline").__package__ == f"{PACKAGE}.operators"
    assert ext_module("core.scene").__name__ == f"{PACKAGE}.core.scene"
    # the extension must not touch sys.path (Blender flags that as a policy violation)
    assert not any("radiosity-ext-repo" in p for p in sys.path)


def test_panels_operators_engine_registered(ext):
    for name in PANELS:
        cls = getattr(bpy.types, name, None)
        assert cls is not None, name
        assert cls.bl_idname == name
    assert bpy.types.RADIOSITY_PT_render.bl_context == "render"
    assert bpy.types.RADIOSITY_PT_view3d.bl_space_type == 'VIEW_3D'
    for op in OPERATORS:
        assert _registered_operator(op), op
    assert _engine_selectable()


def test_settings_defaults_match_core(ext, empty_scene):
    settings_mod = ext_module("core.settings")
    s = empty_scene.radiosity
    assert s.method == "F"
    # the thread count is Blender's (Render > Performance), not a default of the core's
    threads = empty_scene.render.threads
    assert s.to_solver_settings() == dataclasses.replace(settings_mod.SolverSettings(),
                                                         threads=threads)
    # the panel's one deliberate difference: the uncertainty allocation (ui/properties.py)
    assert s.to_local_settings() == dataclasses.replace(settings_mod.LocalPassSettings(),
                                                        ray_allocation="uncertainty",
                                                        threads=threads)
    ob = bpy.data.objects.new("Empty", None)
    assert ob.radiosity_lightmap.enabled is False
    assert ob.radiosity_lightmap.resolution == 128
    assert bpy.context.window_manager.radiosity_job.running is False


def test_trivial_operator_clears_cache_files(ext, empty_scene):
    cache = ext_module("operators.cache")
    os.makedirs(cache.cache_dir(), exist_ok=True)
    stale = os.path.join(cache.cache_dir(), "solution_0123456789abcdef0123.npz")
    with open(stale, "wb") as f:
        f.write(b"not a solution")
    empty_scene.radiosity.last_stats = '{"operation": "solve"}'
    assert bpy.ops.radiosity.clear_solution() == {'FINISHED'}
    assert not os.path.exists(stale)
    assert empty_scene.radiosity.last_stats == ""


def test_solve_without_geometry_reports_error_not_traceback(ext, empty_scene):
    # An empty scene is bad input: the operator reports an error (RuntimeError in background
    # mode carries the report) whether or not the gatherer/solver exist yet.
    with pytest.raises(RuntimeError) as e:
        bpy.ops.radiosity.solve()
    assert "Error" in str(e.value)
    assert "Traceback" not in str(e.value)


def test_unregister_and_register_again(ext, empty_scene):
    cli = ext_module("operators.cli")
    assert len(cli._handles) == 1
    addon_utils.disable(PACKAGE, default_set=True, handle_error=None)
    try:
        for name in PANELS:
            assert getattr(bpy.types, name, None) is None, name
        assert not _registered_operator("solve")
        assert not hasattr(bpy.types.Scene, "radiosity")
        assert not hasattr(bpy.types.Object, "radiosity_lightmap")
        assert len(cli._handles) == 0
        assert not _engine_selectable()
    finally:
        mod = addon_utils.enable(PACKAGE, default_set=True, handle_error=None)
    assert mod is not None
    for name in PANELS:
        assert getattr(bpy.types, name, None) is not None, name
    assert _registered_operator("solve_and_render")
    assert bpy.context.scene.radiosity.method == "F"
    assert len(ext_module("operators.cli")._handles) == 1


class _Layout:
    """A stand-in for UILayout that checks what a panel draws: every ``prop`` names a real
    property of its data, every ``operator`` a registered operator."""

    def __init__(self, log):
        self.log = log

    def __getattr__(self, name):
        if name in ("row", "column", "box", "split", "column_flow", "grid_flow"):
            return lambda *a, **k: _Layout(self.log)
        if name == "prop":
            return self._prop
        if name == "prop_search":
            return self._prop_search
        if name == "operator":
            return self._operator
        if name in ("label", "progress", "separator"):
            return lambda *a, **k: self.log.append((name, k.get("text")))
        raise AttributeError(name)

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)      # use_property_split, enabled, scale_y ...

    def _prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, name
        self.log.append(("prop", name))

    def _prop_search(self, data, name, search_data, search_name, **kw):
        assert name in data.bl_rna.properties, name
        assert search_name in search_data.bl_rna.properties, search_name
        self.log.append(("prop", name))

    def _operator(self, idname, **kw):
        mod, op = idname.split(".")
        getattr(getattr(bpy.ops, mod), op).get_rna_type()
        self.log.append(("operator", idname))


def test_panels_draw_real_properties_and_operators(ext, empty_scene):
    panels = ext_module("ui.panels")
    ob = bpy.data.objects.new("Plane", bpy.data.meshes.new("Plane"))
    empty_scene.collection.objects.link(ob)
    ob.radiosity_lightmap.image = bpy.data.images.new("lm", 4, 4)
    empty_scene.radiosity.last_stats = ('{"operation": "render", "solution": "memory", '
                                        '"elements": 12, "links": 40, "rays_per_pixel": 3.5, '
                                        '"seconds": {"render": 0.5}, "total_seconds": 0.5, '
                                        '"warnings": ["a warning"]}')

    class Ctx:
        scene = empty_scene
        window_manager = bpy.context.window_manager
        active_object = ob
        object = ob

    log = []
    for cls in panels.classes:
        p = type("Panel", (), {})()        # draw() only uses self.layout
        p.layout = _Layout(log)
        cls.draw(p, Ctx)
    ops = {x for k, x in log if k == "operator"}
    assert {"radiosity.solve", "radiosity.render", "radiosity.solve_and_render",
            "radiosity.bake_vertex", "radiosity.bake_lightmaps",
            "radiosity.clear_solution"} <= ops
    props = {x for k, x in log if k == "prop"}
    assert {"method", "rays", "samples_per_pixel", "refine_tolerance", "min_element_area",
            "memory_budget_mb", "iteration_tolerance", "output_dir", "enabled", "resolution",
            "uv_map"} <= props
    labels = [x for k, x in log if k == "label"]
    assert "40" in labels and "a warning" in labels          # the last run's statistics
    # the thread count, read-only: Blender's own Performance setting
    assert f"Threads: Auto ({empty_scene.render.threads}), from Render > Performance" in labels
    empty_scene.render.threads_mode, empty_scene.render.threads = 'FIXED', 3
    log.clear()
    panels.RADIOSITY_PT_render.draw(p, Ctx)
    assert ("label", "Threads: 3, from Render > Performance") in log
    # while a job runs the panel shows its progress bar
    wm = bpy.context.window_manager
    wm.radiosity_job.running, wm.radiosity_job.status = True, "solve: refine 40%"
    try:
        log.clear()
        panels.RADIOSITY_PT_render.draw(p, Ctx)
        assert ("progress", "solve: refine 40%") in log
        assert ("operator", "radiosity.cancel") in log
    finally:
        wm.radiosity_job.running = False
