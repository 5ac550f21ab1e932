"""The Blender world -> :class:`core.scene.Sky`.

A constant Background (unlinked Color and Strength) is the exact special case: its radiance is
``Color * Strength`` (measured: a white diffuse plane under Background strength 1 renders 1.0,
``tests/blender/test_gather_units.py``). Any other world node tree is evaluated by Blender
itself: Cycles renders the world alone through an equirectangular panoramic camera in a
temporary scene (a copy of the world, so the user's world and its settings are untouched; the
temporary scene, camera, world copy and any image are deleted afterwards).

The map follows :class:`core.scene.Sky`: row 0 at the zenith, ``u = 0.5 - atan2(y, x)/(2 pi)``,
``v = 0.5 + asin(z)/pi``. Measured (bpy 4.5 and 5.3): an equirectangular camera with rotation
(90 deg, 0, -90 deg) and the default longitude (-pi, pi) / latitude (-pi/2, pi/2) ranges renders
exactly this layout (world colour = direction, max error 0.019 = the pixel-footprint average).
Each pixel is the box-filtered mean radiance over its (u, v) cell.
"""
from __future__ import annotations

import contextlib
import math
import os
import shutil
import sys
import tempfile

import numpy as np

from ..core.scene import Sky

#: Samples per pixel of the world map render (the world alone is cheap to sample).
WORLD_SAMPLES = 128


def _follow(sock):
    from .gather_materials import follow_link as f
    if not sock.is_linked:
        return None, None
    lk = sock.links[0]
    if lk.is_muted or not lk.is_valid:
        return None, None
    return f(lk)


def constant_world_radiance(world):
    """(3,) radiance if the world is a constant colour, else None (it needs rendering).

    Also returns zeros for a world whose output has nothing linked (Cycles renders it black).
    """
    import bpy
    from .gather_materials import socket_default
    if world is None:
        return np.zeros(3)
    uses_nodes = world.node_tree is not None and (bpy.app.version >= (5, 0, 0) or world.use_nodes)
    if not uses_nodes:
        return np.array(world.color[:3], np.float64)
    nt = world.node_tree
    out = nt.get_output_node("CYCLES")
    if out is None:
        return np.zeros(3)
    surf = out.inputs["Surface"]
    node, sock = _follow(surf)
    if node is None or sock is None:
        return np.zeros(3)
    if node.type in ("BACKGROUND", "EMISSION"):
        c, s = node.inputs["Color"], node.inputs["Strength"]
        if not c.is_linked and not s.is_linked:
            return np.asarray(socket_default(c), np.float64)[:3] * float(s.default_value)
    return None


def _read_exr(path):
    """(H, W, 3) float32, row 0 at the top."""
    import bpy
    try:
        bpy.utils.expose_bundled_modules()
        import OpenImageIO as oiio
        inp = oiio.ImageInput.open(path)
        if inp is None:
            raise RuntimeError(oiio.geterror())
        a = np.asarray(inp.read_image(format=oiio.FLOAT))
        inp.close()
        return a.reshape(a.shape[0], a.shape[1], -1)[..., :3].astype(np.float32)
    except ImportError:
        img = bpy.data.images.load(path, check_existing=False)
        try:
            img.colorspace_settings.name = "Non-Color"
            w, h = img.size
            px = np.empty(w * h * img.channels, np.float32)
            img.pixels.foreach_get(px)
            return px.reshape(h, w, img.channels)[::-1, :, :3].copy()
        finally:
            bpy.data.images.remove(img)


@contextlib.contextmanager
def _renderer_log_silenced():
    """Send what Blender's renderer prints to file descriptor 1 ('Fra:1 Mem:...' per update,
    'Saved: ...', 'Time: ...') to the null device while it runs. A world capture is a step of
    gathering, not a render the user asked for, and its 40-odd log lines would bury the
    extension's own progress in the console. Errors still reach the user: a failed render
    raises in Python. Where descriptor 1 cannot be redirected, nothing is silenced."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def render_world_map(world, resolution=64, samples=WORLD_SAMPLES) -> np.ndarray:
    """Render ``world`` into an (resolution//2, resolution, 3) equirectangular radiance map."""
    import bpy
    width = max(8, int(resolution))
    height = max(4, width // 2)
    had_render_result = "Render Result" in bpy.data.images
    tmpdir = tempfile.mkdtemp(prefix="radiosity_world_")
    scene = cam_data = cam_ob = wcopy = None
    try:
        wcopy = world.copy()
        wcopy.name = ".radiosity_world_eval"
        vis = getattr(wcopy, "cycles_visibility", None)
        if vis is not None and hasattr(vis, "camera"):
            vis.camera = True
        scene = bpy.data.scenes.new(".radiosity_world_eval")
        scene.world = wcopy
        cam_data = bpy.data.cameras.new(".radiosity_world_eval")
        cam_data.type = "PANO"
        if hasattr(cam_data, "panorama_type"):
            cam_data.panorama_type = "EQUIRECTANGULAR"
        else:                                           # Blender < 4.0
            cam_data.cycles.panorama_type = "EQUIRECTANGULAR"
        cam_data.longitude_min, cam_data.longitude_max = -math.pi, math.pi
        cam_data.latitude_min, cam_data.latitude_max = -math.pi / 2, math.pi / 2
        cam_ob = bpy.data.objects.new(".radiosity_world_eval", cam_data)
        cam_ob.rotation_euler = (math.pi / 2, 0.0, -math.pi / 2)
        scene.collection.objects.link(cam_ob)
        scene.camera = cam_ob
        r = scene.render
        r.engine = "CYCLES"
        r.resolution_x, r.resolution_y, r.resolution_percentage = width, height, 100
        r.film_transparent = False
        r.use_compositing = False
        r.use_sequencer = False
        r.use_border = False
        r.pixel_aspect_x = r.pixel_aspect_y = 1.0
        r.image_settings.file_format = "OPEN_EXR"
        r.image_settings.color_depth = "32"
        r.filepath = os.path.join(tmpdir, "world.exr")
        vs = scene.view_settings
        vs.view_transform = "Standard"
        vs.look = "None"
        vs.exposure = 0.0
        vs.gamma = 1.0
        c = scene.cycles
        c.device = "CPU"
        c.samples = int(samples)
        c.use_adaptive_sampling = False
        c.use_denoising = False
        c.pixel_filter_type = "BOX"
        c.filter_width = 1.0
        c.sample_clamp_direct = 0.0
        c.sample_clamp_indirect = 0.0
        c.film_exposure = 1.0
        # The user's last render is safe: Render Result shows the render of the scene it is
        # looked at from (each scene keeps its own), and no render slot is touched (measured:
        # ``test_world_render_keeps_the_users_render_result``).
        with _renderer_log_silenced():
            bpy.ops.render.render(write_still=True, scene=scene.name)
        img = _read_exr(r.filepath)
    finally:
        if not had_render_result and "Render Result" in bpy.data.images:
            bpy.data.images.remove(bpy.data.images["Render Result"])
        if scene is not None:
            bpy.data.scenes.remove(scene)
        if cam_ob is not None:
            bpy.data.objects.remove(cam_ob)
        if cam_data is not None:
            bpy.data.cameras.remove(cam_data)
        if wcopy is not None:
            bpy.data.worlds.remove(wcopy)
        shutil.rmtree(tmpdir, ignore_errors=True)
    img = np.asarray(img, np.float64)
    if img.shape[:2] != (height, width):
        raise RuntimeError(f"world render has shape {img.shape}, expected {(height, width)}")
    return np.maximum(np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0), 0.0)


_SIMPLE_PROPS = {"BOOLEAN", "INT", "FLOAT", "STRING", "ENUM"}
#: Rendered maps by world signature (a world evaluated once is not rendered again; this also
#: serves gathering from a render thread, where no render can be started).
_MAP_CACHE: dict = {}
_MAP_CACHE_SIZE = 8


def _props_signature(struct, out: list, depth=0):
    for p in struct.bl_rna.properties:
        if p.identifier in ("rna_type", "name", "location", "width", "height", "select",
                            "dimensions", "location_absolute", "warning_propagation",
                            "use_nodes") or getattr(p, "is_deprecated", False):
            continue
        if p.type in _SIMPLE_PROPS:
            try:
                v = getattr(struct, p.identifier)
            except AttributeError:
                continue
            out.append(f"{p.identifier}={v!r}" if not getattr(p, "is_array", False)
                       else f"{p.identifier}={tuple(v)!r}")
        elif p.type == "POINTER" and depth < 2:
            v = getattr(struct, p.identifier, None)
            if v is None:
                continue
            if isinstance(v, _bpy_id_types()):
                path = getattr(v, "filepath", "") or ""
                mtime = ""
                if path:
                    import bpy
                    try:
                        mtime = os.path.getmtime(bpy.path.abspath(path))
                    except OSError:
                        pass
                out.append(f"{p.identifier}->{v.name_full}:{path}:{mtime}:"
                           f"{getattr(v, 'is_dirty', '')}")
                if hasattr(v, "nodes"):
                    _tree_signature(v, out, depth + 1)


def _bpy_id_types():
    import bpy
    return (bpy.types.ID,)


def _tree_signature(nt, out: list, depth=0):
    for n in nt.nodes:
        out.append(f"node {n.name} {n.bl_idname} mute={n.mute}")
        _props_signature(n, out, depth)
        for sk in n.inputs:
            if hasattr(sk, "default_value"):
                v = sk.default_value
                try:
                    v = tuple(v)
                except TypeError:
                    pass
                out.append(f"  in {sk.identifier}={v!r}")
    for lk in nt.links:
        out.append(f"link {lk.from_node.name}.{lk.from_socket.identifier}->"
                   f"{lk.to_node.name}.{lk.to_socket.identifier} {lk.is_muted}")


def world_signature(world, resolution) -> str:
    """A text that changes when anything rendering the world could change."""
    import hashlib
    out = [f"res={resolution}"]
    _props_signature(world, out)
    if world.node_tree is not None:
        _tree_signature(world.node_tree, out)
    return hashlib.sha1("\n".join(out).encode()).hexdigest()


def _world_map(world, resolution, warnings):
    import threading
    key = world_signature(world, resolution)
    if key in _MAP_CACHE:
        return _MAP_CACHE[key]
    if threading.current_thread() is not threading.main_thread():
        if warnings is not None:
            warnings.append(f"world '{world.name}' could not be evaluated from a render thread: "
                            "its viewport colour is used (solve or render once from the main "
                            "window or the command line first)")
        return None
    try:
        m = render_world_map(world, resolution)
    except Exception as e:             # no Cycles, a failed render: degrade, do not abort
        if warnings is not None:
            warnings.append(f"world '{world.name}' could not be evaluated ({e}): its viewport "
                            "colour is used")
        return None
    while len(_MAP_CACHE) >= _MAP_CACHE_SIZE:
        _MAP_CACHE.pop(next(iter(_MAP_CACHE)))
    _MAP_CACHE[key] = m
    return m


def gather_world(scene, resolution=64, warnings=None) -> Sky:
    """The scene's world as a Sky: a constant radiance, or a rendered equirectangular map."""
    world = scene.world
    vis = getattr(world, "cycles_visibility", None) if world is not None else None
    if vis is not None and not getattr(vis, "diffuse", True):
        if warnings is not None:
            warnings.append(f"world '{world.name}' is invisible to diffuse rays: it lights nothing")
        return Sky(np.zeros(3))
    const = constant_world_radiance(world)
    if const is not None:
        return Sky(np.maximum(np.asarray(const, np.float64), 0.0))
    if warnings is not None:
        for n in world.node_tree.nodes:
            if n.type == "LIGHT_PATH":
                warnings.append(f"world '{world.name}' uses a Light Path node: the map is what "
                                "camera rays see")
                break
    m = _world_map(world, resolution, warnings)
    if m is None:
        return Sky(np.maximum(np.array(world.color[:3], np.float64), 0.0))
    m = m.copy()
    if not np.any(m > 0):
        return Sky(np.zeros(3))
    return Sky(m)
