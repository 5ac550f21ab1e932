"""Writing results into the .blend and the output folder (main thread, one step per run)."""
from __future__ import annotations

import os
import re

import bpy
import numpy as np

from .pipeline import RENDER_IMAGE_NAME, VERTEX_ATTRIBUTE

_LINEAR_NAMES = ("Linear Rec.709", "Linear", "Linear Rec.709 (sRGB)")


def set_linear(img) -> None:
    """Mark ``img`` as scene-linear Rec.709 (the name differs between OCIO configs)."""
    items = img.colorspace_settings.bl_rna.properties["name"].enum_items
    names = {it.identifier for it in items}
    for n in _LINEAR_NAMES:
        if n in names:
            img.colorspace_settings.name = n
            return


#: Device names Windows reserves (with any extension), case-insensitively.
_WINDOWS_RESERVED = {"CON", "PRN", "AUX", "NUL", *(f"COM{i}" for i in range(1, 10)),
                     *(f"LPT{i}" for i in range(1, 10))}


def safe_filename(name: str) -> str:
    """``name`` as a file name on every platform: letters of any script kept; path separators,
    characters Windows forbids and control characters replaced by ``_``; a name Windows
    reserves for a device (``CON``, ``nul.x``, ``COM1``...) gets a ``_`` suffix."""
    out = re.sub(r'[\x00-\x1f\x7f<>:"/\\|?*]+', "_", name).strip(" .")
    if out.split(".")[0].upper() in _WINDOWS_RESERVED:
        out += "_"
    return out or "object"


def unique_filenames(names) -> list:
    """:func:`safe_filename` of each name, made unique (case-insensitively: macOS and Windows
    file systems ignore case) by a ``_2``, ``_3``... suffix."""
    used, out = set(), []
    for n in names:
        base = safe_filename(n)
        cand, k = base, 1
        while cand.casefold() in used:
            k += 1
            cand = f"{base}_{k}"
        used.add(cand.casefold())
        out.append(cand)
    return out


def _core_imageio():
    # core.imageio imports OpenImageIO lazily; in the bpy module it must be exposed first, and
    # the core never imports bpy, so the Blender side does it here
    bpy.utils.expose_bundled_modules()
    from ..core import imageio
    return imageio


def pixels_to_image(name: str, rgb: np.ndarray, *, existing_ok=True):
    """A float, linear Image datablock holding ``rgb`` (H, W, 3), row 0 at the top.

    An existing image of that name is reused only if it is still a generated float buffer (what
    an earlier run made). One the user has saved, packed or replaced is never removed (nodes may
    use it): it is renamed ``<name> (saved)`` and a new ``<name>`` made."""
    h, w = rgb.shape[:2]
    img = bpy.data.images.get(name) if existing_ok else None
    if img is not None and (not img.is_float or img.source != 'GENERATED'):
        img.name = f"{name} (saved)"
        img = None
    if img is None:
        img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    elif tuple(img.size) != (w, h):
        img.scale(w, h)
    set_linear(img)
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = rgb
    img.pixels.foreach_set(rgba[::-1].ravel())     # Blender's rows are bottom-up
    img.update()
    return img


def show_in_image_editors(img) -> None:
    wm = bpy.context.window_manager
    for window in getattr(wm, "windows", []):
        screen = window.screen
        if screen is None:
            continue
        for area in screen.areas:
            if area.type == 'IMAGE_EDITOR':
                area.spaces.active.image = img
                area.tag_redraw()


class _ImageSettings:
    """Temporarily switch ``scene.render.image_settings`` to an 8-bit PNG."""

    def __init__(self, scene):
        self.s = scene.render.image_settings
        self.saved = {}

    def __enter__(self):
        for k, v in (("media_type", 'IMAGE'), ("file_format", 'PNG'), ("color_mode", 'RGB'),
                     ("color_depth", '8')):
            if hasattr(self.s, k):
                self.saved[k] = getattr(self.s, k)
                try:
                    setattr(self.s, k, v)
                except (TypeError, ValueError):
                    pass
        return self

    def __exit__(self, *exc):
        for k in ("media_type", "file_format", "color_mode", "color_depth"):
            if k in self.saved:
                try:
                    setattr(self.s, k, self.saved[k])
                except (TypeError, ValueError):
                    pass
        return False


def save_png_view_transformed(img, scene, path: str) -> None:
    """Save ``img`` as PNG through the scene's view transform and look (like a render)."""
    with _ImageSettings(scene):
        img.save_render(path, scene=scene)


def write_render(context, scene, rgb, prep, metadata: dict) -> list:
    # The files first: a folder that cannot be written fails before the image is replaced.
    files = []
    if prep.write_exr or prep.write_png:
        os.makedirs(prep.output_dir, exist_ok=True)
    if prep.write_exr:
        path = os.path.join(prep.output_dir, prep.output_name + ".exr")
        _core_imageio().write_exr(path, rgb, metadata)
        files.append(path)
    img = pixels_to_image(RENDER_IMAGE_NAME, rgb)
    if prep.write_png:
        path = os.path.join(prep.output_dir, prep.output_name + ".png")
        save_png_view_transformed(img, scene, path)
        files.append(path)
    show_in_image_editors(img)
    return files


def write_vertex_colors(results) -> list:
    """Corner-domain FLOAT_COLOR attribute ``Radiosity`` (linear radiance) on each mesh."""
    warnings = []
    for m, radiance, _stats in results:
        ob = bpy.data.objects.get(m.object_name)
        if ob is None or ob.type != 'MESH':
            warnings.append(f"{m.object_name}: removed while baking; skipped")
            continue
        me = ob.data
        if me.is_editmode:
            warnings.append(f"{ob.name}: in Edit Mode when the bake finished; skipped (bake "
                            f"again in Object Mode)")
            continue
        if len(me.loops) != len(radiance):
            warnings.append(f"{ob.name}: its mesh changed while baking; skipped")
            continue
        attr = me.color_attributes.get(VERTEX_ATTRIBUTE)
        if attr is None and me.attributes.get(VERTEX_ATTRIBUTE) is not None:
            warnings.append(f"{ob.name}: has a non-colour attribute {VERTEX_ATTRIBUTE!r}; "
                            f"skipped (rename it to bake)")
            continue
        if attr is not None and (attr.domain != 'CORNER' or attr.data_type != 'FLOAT_COLOR'):
            me.color_attributes.remove(attr)
            attr = None
        if attr is None:
            attr = me.color_attributes.new(name=VERTEX_ATTRIBUTE, type='FLOAT_COLOR',
                                           domain='CORNER')
        rgba = np.ones((len(radiance), 4), np.float32)
        rgba[:, :3] = radiance
        attr.data.foreach_set("color", rgba.ravel())
        me.color_attributes.active_color = attr
        try:
            me.attributes.render_color_index = me.color_attributes.find(attr.name)
        except (AttributeError, TypeError):
            pass
        me.update()
    return warnings


LIGHTMAP_NODE = "Radiosity Lightmap"


def preview_in_materials(ob, img, uv_name: str) -> None:
    """Add (or update) an Image Texture node 'Radiosity Lightmap' with its UV Map node in each
    of ``ob``'s materials. Nothing is connected to the shader: the node is there to inspect and
    to wire by hand; the user's shading is unchanged."""
    for slot in ob.material_slots:
        mat = slot.material
        if mat is None or mat.node_tree is None:
            continue
        nodes = mat.node_tree.nodes
        tex = nodes.get(LIGHTMAP_NODE)
        if tex is None:
            tex = nodes.new("ShaderNodeTexImage")
            tex.name = tex.label = LIGHTMAP_NODE
            tex.location = (-600, 400)
        tex.image = img
        uvn = nodes.get(LIGHTMAP_NODE + " UV")
        if uvn is None:
            uvn = nodes.new("ShaderNodeUVMap")
            uvn.name = uvn.label = LIGHTMAP_NODE + " UV"
            uvn.location = (-800, 400)
            mat.node_tree.links.new(uvn.outputs["UV"], tex.inputs["Vector"])
        uvn.uv_map = uv_name
        nodes.active = tex


def _oiio():
    bpy.utils.expose_bundled_modules()
    import OpenImageIO
    return OpenImageIO


def write_hdr(path: str, rgb: np.ndarray) -> None:
    """Radiance RGBE ``.hdr`` (linear) through Blender's OpenImageIO; row 0 at the top."""
    oiio = _oiio()
    a = np.ascontiguousarray(np.asarray(rgb, np.float32)[..., :3])
    spec = oiio.ImageSpec(a.shape[1], a.shape[0], 3, "float")
    out = oiio.ImageOutput.create(path)
    if out is None or not out.open(path, spec) or not out.write_image(a):
        raise OSError(f"cannot write {path}: {oiio.geterror()}")
    out.close()


def blend_relative(path: str) -> str:
    """``path`` relative to the saved .blend (``//...``), so that the file and its lightmaps
    move together; absolute for an unsaved file or another drive (Windows)."""
    if not bpy.data.filepath:
        return path
    try:
        return bpy.path.relpath(path)
    except ValueError:
        return path


def write_lightmaps(results, prep):
    files, warnings = [], []
    folder = os.path.join(prep.output_dir, "lightmaps")
    os.makedirs(folder, exist_ok=True)
    io = _core_imageio()
    live = []
    for m, lm in results:
        ob = bpy.data.objects.get(m.object_name)
        if ob is None:
            warnings.append(f"{m.object_name}: removed while baking; skipped")
            continue
        live.append((ob, m, lm))
    stems = unique_filenames(ob.name for ob, _, _ in live)
    previewed = {}                              # material name -> the object its node shows
    for (ob, m, lm), stem_name in zip(live, stems):
        path = os.path.join(folder, stem_name + ".exr")
        io.write_exr(path, lm, {"radiosity:object": ob.name, "radiosity:uv_map": m.uv_name,
                                "radiosity:method": prep.local.method})
        files.append(path)
        img = bpy.data.images.load(path, check_existing=True)
        img.filepath = blend_relative(path)
        img.reload()
        img.name = f"{ob.name} Radiosity Lightmap"
        set_linear(img)
        ob.radiosity_lightmap.image = img
        stem = os.path.splitext(path)[0]
        if prep.lightmap_hdr:
            write_hdr(stem + ".hdr", lm)
            files.append(stem + ".hdr")
        if prep.lightmap_png:
            save_png_view_transformed(img, bpy.data.scenes[prep.scene_name], stem + ".png")
            files.append(stem + ".png")
        if prep.lightmap_preview:
            for slot in ob.material_slots:
                mat = slot.material
                if mat is not None and previewed.get(mat.name, ob.name) != ob.name:
                    warnings.append(f"material {mat.name!r} is shared by {previewed[mat.name]} "
                                    f"and {ob.name}: its '{LIGHTMAP_NODE}' node shows "
                                    f"{ob.name}'s lightmap")
                if mat is not None:
                    previewed[mat.name] = ob.name
            preview_in_materials(ob, img, m.uv_name)
    return files, warnings
