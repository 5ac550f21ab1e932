"""Blender materials -> diffuse reflectance, emission and textures, as Cycles renders them.

Only the parts of a node tree that a diffuse radiosity solver can use are read: the surface
shader's diffuse colour (Principled Base Color, Diffuse Color, an Image Texture feeding them) and
its emission (Principled Emission Color x Emission Strength, the Emission shader). Scalar and
colour inputs may be driven by small networks of Math / Mix / Value / RGB / Invert / Clamp /
Map Range / Separate-Combine nodes and by Geometry.Backfacing: the network is evaluated once for
the front side (Backfacing = 0) and once for the back side (Backfacing = 1). That is how the
usual one-sided emitter, ``Emission Strength = s * (1 - Backfacing)``, is recognised: it emits
``s`` from the front and 0 from the back. Anything else is approximated by a diffuse colour and
reported once per material.

Measured against Cycles (bpy 4.5.15 and 5.3.0, CPU, white diffuse plane under a sun, see
``tests/blender/test_gather_units.py``):

* Principled (Roughness 1, Specular IOR Level 0) renders ``Base Color * E / pi``: albedo = Base Color.
* A material without nodes (4.x ``use_nodes = False``) renders its viewport ``diffuse_color``;
  in 5.x ``use_nodes`` is ignored and the node tree is always used.
* No material (or an empty slot) renders as albedo 0.8 (4.5: Cycles' default diffuse 0.8;
  5.3: a default Principled with Base Color 0.8).
* A node tree whose output has nothing linked (or no output node) renders black.
* Emission shader / Principled emission: radiance = Color x Strength on both faces
  (exitance ``pi * Color * Strength``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

#: Rec.709 luminance, Blender's default colour -> float conversion (``rgb_to_grayscale``).
LUMA = np.array([0.2126, 0.7152, 0.0722])

#: Cycles' albedo for an object without a material (measured, see module docstring).
DEFAULT_ALBEDO = 0.8

#: Textures larger than this (pixels per side) are box-averaged down for the local pass.
MAX_TEXTURE_SIZE = 2048

#: Largest diffuse reflectance handed to the core, which needs rho < 1 to converge.
MAX_REFLECTANCE = 0.999

_REROUTE = "REROUTE"


class Unsupported(Exception):
    """A node or socket the evaluator cannot represent; the message says which."""


@dataclass
class MaterialProps:
    """What the solver needs from one Blender material."""

    name: str
    reflectance: np.ndarray                       # (3,) diffuse albedo (texture mean if textured)
    emission: np.ndarray                          # (3,) front exitance, W/m^2 (= pi * radiance)
    emits_back: bool = True                       # the back side emits ``emission`` too
    texture: Optional[np.ndarray] = None          # (H, W, 3) float64 linear reflectance, row 0 top
    uv_layer: Optional[str] = None                # UV map the texture uses (None: active render map)
    warnings: list = field(default_factory=list)  # user-facing messages (at most one per material)

    @property
    def is_emissive(self) -> bool:
        return bool(np.any(self.emission > 0))


# ---------------------------------------------------------------------------------- images
def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The sRGB transfer function inverted (IEC 61966-2-1), elementwise."""
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.0) + 0.055) / 1.055) ** 2.4)


_LINEAR_SPACES = {"Linear Rec.709", "Linear", "Non-Color", "Raw", "Linear CIE-XYZ E",
                  "Linear Rec.2020", "Linear FilmLight E-Gamut", "ACEScg", "Linear ACES",
                  "Linear DCI-P3 D65", "Generic Data", "Scene Linear"}


def image_linear_rgb(image, notes: list) -> Optional[np.ndarray]:
    """An image datablock's pixels as (H, W, 3) float64 linear RGB, row 0 at the top.

    Byte images are stored in their file's colour space: ``Image.pixels`` of an sRGB byte image
    still holds the sRGB-encoded values (0.5 stays 0.502), so they are linearised here. Float
    images are held in scene-linear already. Reading ``pixels`` loads the image buffer but
    changes nothing in the datablock.
    """
    if image is None:
        notes.append("an Image Texture has no image")
        return None
    w, h = (int(x) for x in image.size)
    ch = int(image.channels)
    if w * h == 0 or ch == 0:
        notes.append(f"image '{image.name}' has no pixels (missing file?)")
        return None
    if image.source == "TILED":
        notes.append(f"image '{image.name}' is a UDIM tile set: only its first tile is used")
    px = np.empty(w * h * ch, np.float32)
    image.pixels.foreach_get(px)
    px = px.reshape(h, w, ch)[::-1]
    rgb = px[..., :3] if ch >= 3 else np.repeat(px[..., :1], 3, axis=2)
    rgb = np.asarray(rgb, np.float64)
    space = image.colorspace_settings.name
    if not image.is_float:
        if space == "sRGB":
            rgb = srgb_to_linear(rgb)
        elif space not in _LINEAR_SPACES:
            notes.append(f"image '{image.name}' colour space '{space}' is read as sRGB")
            rgb = srgb_to_linear(rgb)
    rgb = np.clip(np.nan_to_num(rgb, nan=0.0, posinf=0.0, neginf=0.0), 0.0, None)
    big = max(h, w)
    if big > MAX_TEXTURE_SIZE:
        f = int(math.ceil(big / MAX_TEXTURE_SIZE))
        hh, ww = (h // f) * f, (w // f) * f
        if hh and ww:
            rgb = rgb[:hh, :ww].reshape(hh // f, f, ww // f, f, 3).mean(axis=(1, 3))
    return np.ascontiguousarray(rgb)


# ---------------------------------------------------------------------------------- evaluator
def follow_link(link):
    """The (node, output socket) a link comes from, through reroutes and muted nodes."""
    node, sock = link.from_node, link.from_socket
    for _ in range(256):
        if node.type == _REROUTE or node.mute:
            src = None
            if node.type == _REROUTE:
                src = node.inputs[0]
            else:
                for il in node.internal_links:
                    if il.to_socket == sock:
                        src = il.from_socket
                        break
            if src is None:
                return None, None
            if not src.is_linked:
                return src, None          # an unlinked input: its default value
            lk = src.links[0]
            if lk.is_muted or not lk.is_valid:
                return src, None
            node, sock = lk.from_node, lk.from_socket
            continue
        return node, sock
    raise Unsupported("a reroute loop")


def _as_color(v) -> np.ndarray:
    if isinstance(v, np.ndarray):
        return v
    return np.full(3, float(v))


def _as_float(v) -> float:
    if isinstance(v, np.ndarray):
        return float(LUMA @ v)
    return float(v)


def socket_default(sock):
    if not hasattr(sock, "default_value"):
        return 0.0
    v = sock.default_value
    try:
        seq = tuple(v)
    except TypeError:
        return float(v)
    return np.array(seq[:3], np.float64) if len(seq) >= 3 else float(seq[0])


def _smoothstep(e0, e1, x):
    t = min(max((x - e0) / (e1 - e0), 0.0), 1.0) if e1 != e0 else float(x >= e0)
    return t * t * (3 - 2 * t)


_MATH = {
    "ADD": lambda a, b, c: a + b, "SUBTRACT": lambda a, b, c: a - b,
    "MULTIPLY": lambda a, b, c: a * b,
    "DIVIDE": lambda a, b, c: a / b if b != 0 else 0.0,
    "MULTIPLY_ADD": lambda a, b, c: a * b + c,
    "POWER": lambda a, b, c: (a ** b) if (a > 0 or float(b).is_integer()) and not (a == 0 and b < 0) else 0.0,
    "MINIMUM": lambda a, b, c: min(a, b), "MAXIMUM": lambda a, b, c: max(a, b),
    "ABSOLUTE": lambda a, b, c: abs(a),
    "LESS_THAN": lambda a, b, c: float(a < b), "GREATER_THAN": lambda a, b, c: float(a > b),
    "SIGN": lambda a, b, c: float(np.sign(a)),
    "COMPARE": lambda a, b, c: float(abs(a - b) <= max(c, 1e-5)),
    "ROUND": lambda a, b, c: math.floor(a + 0.5), "FLOOR": lambda a, b, c: math.floor(a),
    "CEIL": lambda a, b, c: math.ceil(a), "FRACT": lambda a, b, c: a - math.floor(a),
    "SQRT": lambda a, b, c: math.sqrt(a) if a > 0 else 0.0,
    "INVERSE_SQRT": lambda a, b, c: 1 / math.sqrt(a) if a > 0 else 0.0,
    "EXPONENT": lambda a, b, c: math.exp(a),
    "SNAP": lambda a, b, c: math.floor(a / b) * b if b != 0 else 0.0,
}

# Mix blend modes on colours (Blender's ramp_blend), the ones that are plain arithmetic.
_BLEND = {
    "MIX": lambda a, b: b,
    "ADD": lambda a, b: a + b,
    "MULTIPLY": lambda a, b: a * b,
    "SUBTRACT": lambda a, b: a - b,
    "SCREEN": lambda a, b: 1 - (1 - a) * (1 - b),
    "DIFFERENCE": lambda a, b: np.abs(a - b),
    "DARKEN": lambda a, b: np.minimum(a, b),
    "LIGHTEN": lambda a, b: np.maximum(a, b),
}


class _Evaluator:
    """Evaluates colour / scalar sockets of a shader node tree for one side of a surface."""

    def __init__(self, backfacing: float, textures: list, notes: list):
        self.bf = float(backfacing)
        self.textures = textures       # [(image, linear rgb)] met on the way
        self.notes = notes             # approximation reasons

    # -------------------------------------------------------------- sockets
    def value(self, sock, want: str, fallback=None):
        """The value of an input socket as 'color' (3,) or 'float'.

        A link from something the evaluator cannot follow (a procedural texture, a Light Path
        node ...) falls back to ``fallback`` or else to the socket's own value, with a note.
        """
        try:
            v = self._raw(sock)
        except Unsupported as e:
            if fallback is not None:
                v, what = fallback, "the viewport colour"
            else:
                v, what = socket_default(sock), "its own value"
            shown = ", ".join(f"{x:.3g}" for x in np.atleast_1d(np.asarray(v, float)))
            self.notes.append(f"{e} is not supported: {sock.name} uses {what} ({shown})")
        return _as_color(v) if want == "color" else _as_float(v)

    def _raw(self, sock):
        if not sock.is_linked:
            return socket_default(sock)
        link = sock.links[0]
        if link.is_muted or not link.is_valid:
            return socket_default(sock)
        node, out = follow_link(link)
        if node is None:
            return 0.0
        if out is None:                # followed to an unlinked input socket
            return socket_default(node)
        return self.output(node, out)

    def _in(self, node, key):
        """Input by identifier, falling back to name."""
        for s in node.inputs:
            if s.identifier == key and s.enabled:
                return s
        for s in node.inputs:
            if s.name == key and s.enabled:
                return s
        return node.inputs[key]

    # -------------------------------------------------------------- nodes
    def output(self, node, out):
        t = node.type
        if t in ("VALUE", "RGB"):
            return socket_default(out)
        if t == "NEW_GEOMETRY":
            if out.identifier == "Backfacing":
                return self.bf
            raise Unsupported(f"Geometry.{out.name}")
        if t == "MATH":
            ins = [s for s in node.inputs if s.enabled]
            a = [_as_float(self._raw(s)) for s in ins] + [0.0, 0.0, 0.0]
            op = node.operation
            if op not in _MATH:
                raise Unsupported(f"Math node '{op}'")
            r = float(_MATH[op](a[0], a[1], a[2]))
            return min(max(r, 0.0), 1.0) if node.use_clamp else r
        if t == "CLAMP":
            x, lo, hi = (_as_float(self._raw(self._in(node, k))) for k in ("Value", "Min", "Max"))
            if node.clamp_type == "RANGE" and lo > hi:
                lo, hi = hi, lo
            return min(max(x, lo), hi)
        if t == "MAP_RANGE":
            if node.data_type != "FLOAT" or node.interpolation_type not in ("LINEAR", "SMOOTHSTEP"):
                raise Unsupported("Map Range (non-linear float)")
            x, a, b, c, d = (_as_float(self._raw(self._in(node, k))) for k in
                             ("Value", "From Min", "From Max", "To Min", "To Max"))
            f = (x - a) / (b - a) if b != a else 0.0
            if node.interpolation_type == "SMOOTHSTEP":
                f = _smoothstep(0.0, 1.0, f)
            r = c + f * (d - c)
            if node.clamp:
                r = min(max(r, min(c, d)), max(c, d))
            return r
        if t == "MIX":                             # ShaderNodeMix (3.4+)
            dt = node.data_type
            if dt not in ("FLOAT", "RGBA"):
                raise Unsupported(f"Mix node on {dt}")
            fac = _as_float(self._raw(self._in(node, "Factor_Float")))
            if node.clamp_factor:
                fac = min(max(fac, 0.0), 1.0)
            if dt == "FLOAT":
                a = _as_float(self._raw(self._in(node, "A_Float")))
                b = _as_float(self._raw(self._in(node, "B_Float")))
                return a + fac * (b - a)
            a = _as_color(self._raw(self._in(node, "A_Color")))
            b = _as_color(self._raw(self._in(node, "B_Color")))
            r = self._blend(node.blend_type, fac, a, b)
            return np.clip(r, 0, 1) if node.clamp_result else r
        if t == "MIX_RGB":                         # legacy ShaderNodeMixRGB
            fac = min(max(_as_float(self._raw(node.inputs[0])), 0.0), 1.0)
            a = _as_color(self._raw(node.inputs[1]))
            b = _as_color(self._raw(node.inputs[2]))
            r = self._blend(node.blend_type, fac, a, b)
            return np.clip(r, 0, 1) if node.use_clamp else r
        if t == "INVERT":
            fac = _as_float(self._raw(self._in(node, "Fac")))
            c = _as_color(self._raw(self._in(node, "Color")))
            return c + fac * ((1 - c) - c)
        if t == "GAMMA":
            c = _as_color(self._raw(self._in(node, "Color")))
            g = _as_float(self._raw(self._in(node, "Gamma")))
            return np.where(c > 0, np.maximum(c, 0) ** g, c)
        if t in ("SEPARATE_COLOR", "SEPRGB", "SEPARATE_XYZ"):
            mode = getattr(node, "mode", "RGB")
            if mode != "RGB":
                raise Unsupported(f"Separate Color in {mode}")
            c = _as_color(self._raw(node.inputs[0]))
            idx = [o.identifier for o in node.outputs].index(out.identifier)
            return float(c[idx])
        if t in ("COMBINE_COLOR", "COMBRGB", "COMBINE_XYZ"):
            mode = getattr(node, "mode", "RGB")
            if mode != "RGB":
                raise Unsupported(f"Combine Color in {mode}")
            return np.array([_as_float(self._raw(s)) for s in node.inputs[:3]])
        if t == "RGBTOBW":
            return _as_float(self._raw(node.inputs[0]))
        if t == "TEX_IMAGE":
            img = node.image
            lin = self._texture(img)
            if lin is None:
                return np.zeros(3) if out.identifier == "Color" else 1.0
            if out.identifier == "Alpha":
                return 1.0
            return lin.reshape(-1, 3).mean(axis=0)
        raise Unsupported(f"'{node.name}' ({node.bl_idname})")

    def _blend(self, mode, fac, a, b):
        if mode not in _BLEND:
            raise Unsupported(f"Mix blend '{mode}'")
        return a + fac * (_BLEND[mode](a, b) - a)

    def _texture(self, img):
        for im, lin in self.textures:
            if im == img:
                return lin
        lin = image_linear_rgb(img, self.notes)
        self.textures.append((img, lin))
        return lin


def _direct_image_node(sock):
    """The Image Texture node feeding ``sock`` directly (through reroutes), or None."""
    if not sock.is_linked:
        return None
    lk = sock.links[0]
    if lk.is_muted or not lk.is_valid:
        return None
    node, out = follow_link(lk)
    if node is not None and out is not None and node.type == "TEX_IMAGE" and out.identifier == "Color":
        return node
    return None


def _image_uv_layer(img_node):
    """(ok, uv map name or None) for the texture coordinates an Image Texture node uses."""
    vec = img_node.inputs["Vector"]
    if not vec.is_linked:
        return True, None
    node, out = follow_link(vec.links[0])
    if node is None:
        return True, None
    if node.type == "UVMAP":
        return True, (node.uv_map or None)
    if node.type == "TEX_COORD" and out is not None and out.identifier == "UV":
        return True, None
    return False, None


# ---------------------------------------------------------------------------------- shaders
@dataclass
class _Shade:
    refl: np.ndarray
    emit_front: np.ndarray          # radiance, front
    emit_back: np.ndarray           # radiance, back
    texture_node: object = None     # Image Texture node of the diffuse colour, if any


def _zero():
    return _Shade(np.zeros(3), np.zeros(3), np.zeros(3))


class ShaderReader:
    def __init__(self, notes, viewport=None):
        self.notes = notes
        self.viewport = viewport            # (3,) the material's viewport colour, or None
        self.textures = []
        self.front = _Evaluator(0.0, self.textures, notes)
        self.back = _Evaluator(1.0, self.textures, notes)

    def both(self, sock, want):
        return self.front.value(sock, want), self.back.value(sock, want)

    def shader(self, sock, depth=0) -> _Shade:
        if depth > 64:
            raise Unsupported("shader nesting too deep")
        if not sock.is_linked:
            return _zero()                      # an unlinked shader socket is black in Cycles
        lk = sock.links[0]
        if lk.is_muted or not lk.is_valid:
            return _zero()
        node, out = follow_link(lk)
        if node is None or out is None:
            return _zero()
        t = node.type
        if t == "BSDF_PRINCIPLED":
            return self._principled(node)
        if t == "BSDF_DIFFUSE":
            col = self.front.value(node.inputs["Color"], "color", self.viewport)
            return _Shade(col, np.zeros(3), np.zeros(3), _direct_image_node(node.inputs["Color"]))
        if t == "EMISSION":
            cf, cb = self.both(node.inputs["Color"], "color")
            sf, sb = self.both(node.inputs["Strength"], "float")
            return _Shade(np.zeros(3), cf * sf, cb * sb)
        if t == "ADD_SHADER":
            a = self.shader(node.inputs[0], depth + 1)
            b = self.shader(node.inputs[1], depth + 1)
            return self._combine(a, b, 1.0, 1.0)
        if t == "MIX_SHADER":
            f = min(max(self.front.value(node.inputs[0], "float"), 0.0), 1.0)
            fb = min(max(self.back.value(node.inputs[0], "float"), 0.0), 1.0)
            a = self.shader(node.inputs[1], depth + 1)
            b = self.shader(node.inputs[2], depth + 1)
            out_s = self._combine(a, b, 1 - f, f)
            # The back side's emission uses the back side's factor.
            out_s.emit_back = (1 - fb) * a.emit_back + fb * b.emit_back
            return out_s
        if t in ("HOLDOUT", "BSDF_TRANSPARENT"):
            self.notes.append(f"{node.bl_label} is treated as black")
            return _zero()
        raise Unsupported(f"shader '{node.name}' ({node.bl_idname})")

    def _combine(self, a, b, wa, wb):
        tex = a.texture_node if (a.texture_node is not None and wb == 0) else \
            b.texture_node if (b.texture_node is not None and wa == 0) else None
        if (a.texture_node is not None or b.texture_node is not None) and tex is None:
            self.notes.append("a texture inside a shader mix is used by its mean colour")
        return _Shade(wa * a.refl + wb * b.refl, wa * a.emit_front + wb * b.emit_front,
                      wa * a.emit_back + wb * b.emit_back, tex)

    def _principled(self, node):
        base_sock = node.inputs["Base Color"]
        base = self.front.value(base_sock, "color", self.viewport)
        ins = {s.name: s for s in node.inputs}

        def f(name, default=0.0):
            s = ins.get(name)
            return self.front.value(s, "float") if s is not None else default

        metallic = f("Metallic")
        transmission = f("Transmission Weight", f("Transmission"))
        alpha = f("Alpha", 1.0)
        if metallic > 0:
            self.notes.append(f"Metallic {metallic:.2g} is approximated as diffuse")
        if transmission > 0:
            self.notes.append(f"Transmission {transmission:.2g} is approximated as diffuse")
            base = base * (1 - min(transmission, 1.0))
        if alpha < 1:
            self.notes.append(f"Alpha {alpha:.2g} is approximated by darkening")
            base = base * max(alpha, 0.0)
        esock = ins.get("Emission Color") or ins.get("Emission")
        ssock = ins.get("Emission Strength")
        if esock is not None:
            cf, cb = self.both(esock, "color")
            sf, sb = self.both(ssock, "float") if ssock is not None else (1.0, 1.0)
            ef, eb = cf * sf, cb * sb
        else:
            ef = eb = np.zeros(3)
        tex = _direct_image_node(base_sock) if (transmission <= 0 and alpha >= 1) else None
        return _Shade(base, ef, eb, tex)


# ---------------------------------------------------------------------------------- public
def _uses_nodes(mat) -> bool:
    import bpy
    if mat.node_tree is None:
        return False
    if bpy.app.version >= (5, 0, 0):
        return True                # 5.x: materials always render their node tree
    return bool(mat.use_nodes)


def default_material(name="(no material)") -> MaterialProps:
    return MaterialProps(name, np.full(3, DEFAULT_ALBEDO), np.zeros(3), True)


def read_material(mat) -> MaterialProps:
    """Diffuse reflectance, emission (exitance), sidedness and texture of a Blender material."""
    if mat is None:
        return default_material()
    name = mat.name
    if not _uses_nodes(mat):
        col = np.array(mat.diffuse_color[:3], np.float64)
        return _finish(MaterialProps(name, col, np.zeros(3), True), [])
    notes: list = []
    reader = ShaderReader(notes, np.array(mat.diffuse_color[:3], np.float64))
    nt = mat.node_tree
    out = nt.get_output_node("CYCLES")
    try:
        if out is None:
            notes.append("no Material Output node: black, as in Cycles")
            shade = _zero()
        else:
            surf = out.inputs["Surface"]
            shade = reader.shader(surf)
            if not surf.is_linked:
                notes.append("nothing is linked to the Material Output: black, as in Cycles")
    except Unsupported as e:
        col = _viewport_or_guess(mat, nt)
        props = MaterialProps(name, col, np.zeros(3), True)
        return _finish(props, [f"{e} is not supported: approximated as diffuse "
                               f"({col[0]:.3g}, {col[1]:.3g}, {col[2]:.3g})"])
    props = MaterialProps(name, shade.refl, np.pi * shade.emit_front, True)
    ef, eb = shade.emit_front, shade.emit_back
    if np.any(ef > 0) or np.any(eb > 0):
        scale = max(float(ef.max()), float(eb.max()))
        if np.allclose(ef, eb, rtol=1e-6, atol=1e-9 * scale):
            props.emits_back = True
        elif np.all(eb <= 1e-9 * scale):
            props.emits_back = False
        elif np.all(ef <= 1e-9 * scale):
            notes.append("emits from the back face only: treated as emitting from both faces")
            props.emission = np.pi * eb
            props.emits_back = True
        else:
            notes.append("front and back emission differ: the front's is used on both faces")
            props.emits_back = True
    if shade.texture_node is not None:
        node = shade.texture_node
        ok, uv = _image_uv_layer(node)
        lin = reader.front._texture(node.image)
        if lin is not None and ok:
            props.texture = lin
            props.uv_layer = uv
            props.reflectance = lin.reshape(-1, 3).mean(axis=0)
        elif not ok:
            notes.append(f"texture '{node.image.name if node.image else '?'}' uses mapped "
                         "coordinates: only its mean colour is used")
    return _finish(props, notes)


def _viewport_or_guess(mat, nt) -> np.ndarray:
    """The best diffuse colour for an unsupported tree: a colour input of the first shader
    linked to the output, else the viewport display colour."""
    try:
        out = nt.get_output_node("CYCLES")
        if out is not None and out.inputs["Surface"].is_linked:
            node, _ = follow_link(out.inputs["Surface"].links[0])
            if node is not None:
                for key in ("Base Color", "Color"):
                    s = node.inputs.get(key)
                    if s is not None and not s.is_linked and hasattr(s, "default_value"):
                        return np.array(tuple(s.default_value)[:3], np.float64)
    except Exception:       # a guess only: fall back to the viewport colour
        pass
    return np.array(mat.diffuse_color[:3], np.float64)


def _finish(props: MaterialProps, notes: list) -> MaterialProps:
    r = np.nan_to_num(np.asarray(props.reflectance, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if np.any(r > 1.0):
        notes.append("reflectance above 1 is clamped")
    props.reflectance = np.clip(r, 0.0, MAX_REFLECTANCE)
    if props.texture is not None:
        props.texture = np.clip(props.texture, 0.0, MAX_REFLECTANCE)
    e = np.nan_to_num(np.asarray(props.emission, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if np.any(e < 0):
        notes.append("negative emission is ignored")
    props.emission = np.maximum(e, 0.0)
    seen, uniq = set(), []
    for n in notes:
        if n not in seen:
            seen.add(n)
            uniq.append(n)
    if uniq:
        props.warnings = [f"material '{props.name}': " + "; ".join(uniq)]
    return props
