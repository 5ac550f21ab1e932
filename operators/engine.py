"""The "Radiosity" render engine: F12, ``blender -b f.blend -E RADIOSITY -f 1`` and ``-a``.

``render()`` runs the same pipeline as the Render button (gather from the render's depsgraph,
the cached solution when valid, the local pass) and puts the image into the Render Result.
Progress goes through ``update_progress``; ``test_break()`` (Esc in the render window) sets the
core's cancel event. The camera is not part of the solution's key, so the frames of an
animation in which only the camera moves reuse one solution.
"""
from __future__ import annotations

import threading

import bpy
import numpy as np

from . import jobs, pipeline

ENGINE_ID = "RADIOSITY"
#: Statistics of the engine's last frame (the engine cannot write to the scene while rendering).
last_stats: dict = {}
#: (frame, where the solution came from) of the last frames rendered, newest last.
history: list = []


class RadiosityRenderEngine(bpy.types.RenderEngine):
    bl_idname = ENGINE_ID
    bl_label = "Radiosity"
    bl_use_preview = False
    bl_use_postprocess = True
    bl_use_shading_nodes_custom = False

    def render(self, depsgraph):
        from ..core.scene import SceneError
        from ..core.settings import Cancelled
        global last_stats
        scene = depsgraph.scene
        cancel = threading.Event()

        def sink(fraction, status):
            self.update_progress(fraction)
            self.update_stats("", f"Radiosity | {status}")
            if self.test_break():
                cancel.set()

        try:
            prep = pipeline.prepare(None, scene, "render", depsgraph=depsgraph,
                                    overrides={"write_exr": False, "write_png": False})
            progress = jobs.Progress(pipeline.progress_weights(prep), sink=sink)
            res = jobs.run_sync(lambda p, c: pipeline.compute(prep, p, c), progress, cancel)
        except Cancelled:
            return
        except (SceneError, pipeline.Unavailable) as e:
            self.report({'ERROR'}, f"Radiosity: {e}")
            return
        except Exception as e:
            import traceback
            traceback.print_exc()
            self.report({'ERROR'}, f"Radiosity: {type(e).__name__}: {e}")
            return
        img = res.image
        h, w = img.shape[:2]
        scale = scene.render.resolution_percentage / 100.0
        rw, rh = int(scene.render.resolution_x * scale), int(scene.render.resolution_y * scale)
        if (rw, rh) != (w, h):
            self.report({'WARNING'}, f"Radiosity: image is {w}x{h}, render size {rw}x{rh}")
        rgba = np.ones((h, w, 4), np.float32)
        rgba[..., :3] = img
        result = self.begin_result(0, 0, w, h)
        result.layers[0].passes["Combined"].rect = rgba[::-1].reshape(-1, 4)
        self.end_result(result)
        last_stats = pipeline.summarize(prep, res)
        history.append((scene.frame_current, res.solution_source))
        del history[:-100]
        self.update_stats("", "Radiosity | " + pipeline.format_summary(last_stats))


def _compatible_panels():
    """Blender's own panels that make sense for this engine (lights, world, camera, output)."""
    wanted = ("DATA_PT_", "WORLD_PT_", "RENDER_PT_format", "RENDER_PT_frame_range",
              "RENDER_PT_output", "RENDER_PT_color_management", "MATERIAL_PT_", "CYCLES_LIGHT_PT",
              "CYCLES_WORLD_PT", "EEVEE_MATERIAL_PT")
    out = []
    for p in bpy.types.Panel.__subclasses__():
        engines = getattr(p, "COMPAT_ENGINES", None)
        if isinstance(engines, set) and p.__name__.startswith(wanted) and (
                "CYCLES" in engines or "BLENDER_RENDER" in engines):
            out.append(p)
    return out


_added_to = []


def register():
    bpy.utils.register_class(RadiosityRenderEngine)
    for p in _compatible_panels():
        if ENGINE_ID not in p.COMPAT_ENGINES:
            p.COMPAT_ENGINES.add(ENGINE_ID)
            _added_to.append(p)


def unregister():
    while _added_to:
        p = _added_to.pop()
        p.COMPAT_ENGINES.discard(ENGINE_ID)
    bpy.utils.unregister_class(RadiosityRenderEngine)
