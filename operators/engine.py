"""The "Radiosity" render engine: F12, ``blender -b f.blend -E RADIOSITY -f 1`` and ``-a``.

``render()`` runs the same pipeline as the Render button (gather from the render's depsgraph,
the cached solution when valid, the local pass) and puts the image into the Render Result.
Progress goes through ``update_progress``; ``test_break()`` (Esc in the render window) sets the
core's cancel event. Each view layer's run writes into that layer's result; with a render region
(``use_border``, cropped or not) the full frame is rendered and the region cut out of it, so the
region's pixels are the full render's (render_image's random streams depend on which pixels are
rendered, so rendering the region alone would not give the same edges). The camera is not part
of the solution's key, so the frames of an animation in which only the camera moves reuse one
solution.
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
        except SceneError as e:
            self.report({'ERROR'}, f"Radiosity: {e}")
            return
        except Exception as e:
            import traceback
            traceback.print_exc()
            self.report({'ERROR'}, f"Radiosity: {type(e).__name__}: {e}")
            return
        if not self._write_result(depsgraph, res.image):
            return
        last_stats = pipeline.summarize(prep, res)
        history.append((scene.frame_current, res.solution_source))
        del history[:-100]
        self.update_stats("", "Radiosity | " + pipeline.format_summary(last_stats))

    def _write_result(self, depsgraph, img) -> bool:
        """Put ``img`` ((H, W, 3), row 0 at the top, the whole camera frame) into this view
        layer's Combined pass. With a render region (``use_border``) Blender's result covers
        only the region, so the region is cut out of the frame. False after an error (reported,
        the result ended without merging)."""
        fw, fh = self.resolution_x, self.resolution_y          # the frame, after the percentage
        h, w = img.shape[:2]
        if (w, h) != (fw, fh):
            self.report({'WARNING'}, f"Radiosity: image is {w}x{h}, render size {fw}x{fh}")
        # Blender's rows go bottom-up; a frame-sized canvas so any region can be cut from it
        frame = np.zeros((fh, fw, 4), np.float32)
        frame[..., 3] = 1.0
        ch, cw = min(h, fh), min(w, fw)
        frame[fh - ch:, :cw, :3] = img[:ch, :cw][::-1]
        x0, y0, rw, rh = _render_region(depsgraph.scene.render, fw, fh)
        result = None
        try:
            # begin_result's x, y count from the region's corner and the result is clipped to
            # the region: asking for the whole frame gives the region's size.
            result = self.begin_result(0, 0, fw, fh, layer=depsgraph.view_layer.name)
            if (result.resolution_x, result.resolution_y) != (rw, rh):
                raise RuntimeError(f"the render result is {result.resolution_x}x"
                                   f"{result.resolution_y}, the render region {rw}x{rh}")
            name = depsgraph.view_layer.name
            layer = next((lay for lay in result.layers if lay.name == name), None)
            if layer is None:
                if len(result.layers) != 1:
                    raise RuntimeError(f"the render result has no view layer {name!r}")
                layer = result.layers[0]
            region = frame[y0:y0 + rh, x0:x0 + rw]
            layer.passes["Combined"].rect = np.ascontiguousarray(region).reshape(-1, 4)
        except Exception as e:
            if result is not None:
                try:
                    self.end_result(result, cancel=True)
                except Exception:
                    pass
            self.report({'ERROR'}, f"Radiosity: could not write the render result "
                                   f"({type(e).__name__}: {e})")
            return False
        try:
            self.end_result(result)
        except Exception as e:
            self.report({'ERROR'}, f"Radiosity: could not end the render result "
                                   f"({type(e).__name__}: {e})")
            return False
        return True


def _render_region(render, fw, fh):
    """(x, y, w, h) of the pixels Blender renders in a ``fw`` x ``fh`` frame, y counted from
    the bottom. Blender truncates ``border * size`` in single precision (render_init_from_main),
    e.g. 0.26..0.74 of 40 px is columns 10..28 (19 px), so the same arithmetic is used here."""
    if not render.use_border:
        return 0, 0, fw, fh
    f = np.float32
    x0, x1 = (int(f(b) * f(fw)) for b in (render.border_min_x, render.border_max_x))
    y0, y1 = (int(f(b) * f(fh)) for b in (render.border_min_y, render.border_max_y))
    return x0, y0, x1 - x0, y1 - y0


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
