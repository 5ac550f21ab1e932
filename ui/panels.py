"""Panels: Properties > Render > Radiosity, the 3D View sidebar tab, Properties > Object."""
from __future__ import annotations

import bpy

def draw_job(layout, context) -> bool:
    """Progress bar and cancel button of a running job; returns True if one is running."""
    job = getattr(context.window_manager, "radiosity_job", None)
    if job is None or not job.running:
        return False
    row = layout.row(align=True)
    if hasattr(row, "progress"):
        row.progress(factor=job.progress, type='BAR', text=job.status or "Working")
    else:  # pragma: no cover - UILayout.progress exists from 4.0
        row.label(text=f"{job.status} {100 * job.progress:.0f}%")
    row.operator("radiosity.cancel", text="", icon='CANCEL')
    return True


def draw_buttons(layout, context):
    running = draw_job(layout, context)
    col = layout.column(align=True)
    col.enabled = not running
    col.scale_y = 1.3
    col.operator("radiosity.solve_and_render", icon='RENDER_STILL')
    row = col.row(align=True)
    row.operator("radiosity.solve", icon='LIGHT')
    row.operator("radiosity.render", icon='IMAGE_DATA')
    col = layout.column(align=True)
    col.enabled = not running
    row = col.row(align=True)
    row.operator("radiosity.bake_vertex", icon='GROUP_VCOL')
    row.operator("radiosity.bake_lightmaps", icon='TEXTURE')
    col.operator("radiosity.clear_solution", icon='TRASH')


def draw_settings(layout, settings):
    layout.use_property_split = True
    layout.use_property_decorate = False
    col = layout.column()
    col.prop(settings, "method")
    sub = col.column(align=True)
    sub.prop(settings, "rays")
    if settings.method in {'E', 'F'}:
        sub.prop(settings, "ray_allocation")
    sub.prop(settings, "samples_per_pixel")
    col.prop(settings, "seed")
    render = getattr(settings.id_data, "render", None)
    if render is not None:
        # read-only: the thread count is Blender's own (Render > Performance > Threads)
        n = f"Auto ({render.threads})" if render.threads_mode == 'AUTO' else str(render.threads)
        row = col.row()
        row.active = False
        row.label(text=f"Threads: {n}, from Render > Performance")


def draw_stats(layout, stats: dict):
    if not stats:
        layout.label(text="No run yet")
        return
    col = layout.column(align=True)

    def line(label, value):
        row = col.row()
        row.label(text=label)
        row.label(text=str(value))

    line("Operation", stats.get("operation", "?"))
    if "solution" in stats:
        line("Solution", stats["solution"])
    if stats.get("cache_file_mb") is not None:
        line("Cache File", f"{stats['cache_file_mb']:,.1f} MB")
    for key, label in (("leaf_elements", "Surface Elements"), ("links", "Links"),
                       ("rays", "Global Rays"),
                       ("rays_per_pixel", "Rays per Pixel"), ("shadow_rays", "Shadow Rays"),
                       ("points", "Points Shaded"), ("residual", "Residual"),
                       ("error_estimate", "Error Estimate")):
        if key in stats and stats[key] is not None:
            v = stats[key]
            line(label, f"{v:.4g}" if isinstance(v, float) else f"{v:,}" if isinstance(v, int)
                 else v)
    seconds = stats.get("seconds") or {}
    for phase, s in seconds.items():
        line(f"  {phase}", f"{s:.2f} s")
    if "total_seconds" in stats:
        line("Total", f"{stats['total_seconds']:.2f} s")
    for w in stats.get("warnings", [])[:5]:
        col.label(text=w, icon='ERROR')


class RADIOSITY_PT_render(bpy.types.Panel):
    bl_idname = "RADIOSITY_PT_render"
    bl_label = "Radiosity"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"

    def draw(self, context):
        settings = context.scene.radiosity
        draw_buttons(self.layout, context)
        draw_settings(self.layout, settings)


def _prop_list(*names):
    """A panel ``draw`` listing scene settings, split-property style."""
    def draw(self, context):
        s = context.scene.radiosity
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        col = layout.column()
        for name in names:
            col.prop(s, name)
    return draw


class _RenderSubPanel:
    """A closed-by-default sub-panel of Properties > Render > Radiosity."""

    bl_parent_id = "RADIOSITY_PT_render"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"
    bl_options = {'DEFAULT_CLOSED'}


class RADIOSITY_PT_render_solver(_RenderSubPanel, bpy.types.Panel):
    bl_idname = "RADIOSITY_PT_render_solver"
    bl_label = "Global Pass"
    draw = _prop_list("refine_for", "refine_tolerance", "min_element_area", "visibility_rays",
                      "iteration_tolerance", "max_iterations", "memory_budget_mb",
                      "row_normalisation", "cache_to_file")


class RADIOSITY_PT_render_output(_RenderSubPanel, bpy.types.Panel):
    bl_idname = "RADIOSITY_PT_render_output"
    bl_label = "Output"
    draw = _prop_list("output_dir", "output_name", "write_exr", "write_png", "lightmap_preview",
                      "lightmap_hdr", "lightmap_png")


class RADIOSITY_PT_render_stats(bpy.types.Panel):
    bl_idname = "RADIOSITY_PT_render_stats"
    bl_label = "Last Run"
    bl_parent_id = "RADIOSITY_PT_render"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"

    def draw(self, context):
        draw_stats(self.layout, context.scene.radiosity.stats())


class RADIOSITY_PT_view3d(bpy.types.Panel):
    bl_idname = "RADIOSITY_PT_view3d"
    bl_label = "Radiosity"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Radiosity"

    def draw(self, context):
        draw_buttons(self.layout, context)
        draw_settings(self.layout, context.scene.radiosity)
        ob = context.active_object
        if ob is not None and ob.type == 'MESH':
            box = self.layout.box()
            box.label(text=f"Lightmap: {ob.name}", icon='TEXTURE')
            draw_lightmap(box, ob)
        box = self.layout.box()
        box.label(text="Last Run", icon='INFO')
        draw_stats(box, context.scene.radiosity.stats())


def draw_lightmap(layout, ob):
    lm = ob.radiosity_lightmap
    layout.use_property_split = True
    layout.use_property_decorate = False
    layout.prop(lm, "enabled")
    col = layout.column()
    col.active = lm.enabled
    col.prop(lm, "resolution")
    col.prop_search(lm, "uv_map", ob.data, "uv_layers", icon='GROUP_UVS')
    col.prop(lm, "margin")
    if lm.image is not None:
        col.prop(lm, "image")


class RADIOSITY_PT_object_lightmap(bpy.types.Panel):
    bl_idname = "RADIOSITY_PT_object_lightmap"
    bl_label = "Radiosity Lightmap"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "object"

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == 'MESH'

    def draw(self, context):
        draw_lightmap(self.layout, context.object)


classes = (RADIOSITY_PT_render, RADIOSITY_PT_render_solver, RADIOSITY_PT_render_output,
           RADIOSITY_PT_render_stats, RADIOSITY_PT_view3d, RADIOSITY_PT_object_lightmap)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
