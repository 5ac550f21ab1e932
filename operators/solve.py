"""Solve, Render, Solve and Render, Clear Solution, Cancel."""
from __future__ import annotations

import bpy

from . import cache, jobs
from .base import RadiosityJobOperator


class RADIOSITY_OT_solve(RadiosityJobOperator, bpy.types.Operator):
    """Run the global pass (hierarchical radiosity) and keep the solution for later renders.
    A solution that is still valid for the scene and settings is reused"""
    bl_idname = "radiosity.solve"
    bl_label = "Solve"
    bl_options = {'REGISTER'}
    operation = "solve"


class RADIOSITY_OT_render(RadiosityJobOperator, bpy.types.Operator):
    """Render the camera view with the local pass into the image 'Radiosity Render' (solving
    first if there is no valid solution)"""
    bl_idname = "radiosity.render"
    bl_label = "Render"
    bl_options = {'REGISTER', 'UNDO'}
    operation = "render"


class RADIOSITY_OT_solve_and_render(RadiosityJobOperator, bpy.types.Operator):
    """Solve (or reuse a valid solution) and render the camera view"""
    bl_idname = "radiosity.solve_and_render"
    bl_label = "Solve and Render"
    bl_options = {'REGISTER', 'UNDO'}
    operation = "solve_and_render"


class RADIOSITY_OT_clear_solution(bpy.types.Operator):
    """Forget every cached radiosity solution (memory and cache files); the next run solves
    again"""
    bl_idname = "radiosity.clear_solution"
    bl_label = "Clear Solution"
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        return not jobs.is_running()

    def execute(self, context):
        n = cache.clear(files=True)
        if context.scene is not None:
            context.scene.radiosity.last_stats = ""
        self.report({'INFO'}, f"Radiosity: cleared {n} cached solution(s)")
        return {'FINISHED'}


class RADIOSITY_OT_cancel(bpy.types.Operator):
    """Cancel the running radiosity job (same as Esc)"""
    bl_idname = "radiosity.cancel"
    bl_label = "Cancel"
    bl_options = {'INTERNAL'}

    @classmethod
    def poll(cls, context):
        return jobs.is_running()

    def execute(self, context):
        jobs.current.cancel.set()
        return {'FINISHED'}


classes = (RADIOSITY_OT_solve, RADIOSITY_OT_render, RADIOSITY_OT_solve_and_render,
           RADIOSITY_OT_clear_solution, RADIOSITY_OT_cancel)
