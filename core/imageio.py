"""Image files through OpenImageIO: linear EXR (and Radiance HDR), display-referred PNG.

Conventions
-----------
* Arrays are (H, W, C) float32 with **row 0 at the top** (OpenImageIO's and EXR's order; Blender's
  ``Image.pixels`` is bottom-up, the operators flip).
* EXR and HDR hold **linear** values written as they are: no colour transform, no clamping. (The
  gotcha this avoids: Blender's ``Image.save`` of a float image writes sRGB-encoded values into
  an EXR, 4.0 becoming 1.825.) EXR pixels are 32-bit float by default (exact round trip), or
  half with ``half=True`` (about 3 significant digits, max 65504).
* PNG takes display-referred values in [0, 1] (already through a view transform); they are
  clipped and rounded to 8 bits. Nothing is applied here.

OpenImageIO comes with Blender (4.5+). In the Blender executable it is importable as is; in the
``bpy`` Python module it is importable only after ``bpy.utils.expose_bundled_modules()``, which
the Blender side calls (the core never imports bpy). It is therefore imported lazily, inside the
functions, and its absence raises :class:`ImageIOError` with a message for the user.
"""
from __future__ import annotations

import os

import numpy as np

from .scene import SceneError


class ImageIOError(SceneError):
    """OpenImageIO is missing, or a file could not be written or read (message for the user)."""


def _oiio():
    try:
        import OpenImageIO
    except ImportError as e:
        raise ImageIOError(
            "OpenImageIO is not available: it comes with Blender 4.5+; in the bpy Python module "
            "call bpy.utils.expose_bundled_modules() before writing or reading images") from e
    return OpenImageIO


def available() -> bool:
    """True when OpenImageIO can be imported (nothing is raised)."""
    try:
        _oiio()
    except ImageIOError:
        return False
    return True


def _as_hwc(image, name="image") -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise ImageIOError(f"{name} must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), "
                           f"got {a.shape}")
    return a


def _attribute_value(v) -> str:
    if isinstance(v, (bytes, bytearray)):
        return v.decode("utf-8", "replace")
    if isinstance(v, (np.generic,)):
        v = v.item()
    return str(v)


def _write(path, pixels: np.ndarray, pixel_type: str, attributes: dict) -> None:
    oiio = _oiio()
    path = os.fspath(path)
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, pixel_type)
    for k, v in attributes.items():
        spec.attribute(str(k), _attribute_value(v))
    out = oiio.ImageOutput.create(path)
    if out is None:
        raise ImageIOError(f"cannot write {path}: {oiio.geterror() or 'unknown file format'}")
    try:
        if not out.open(path, spec):
            raise ImageIOError(f"cannot write {path}: {out.geterror() or oiio.geterror()}")
        if not out.write_image(np.ascontiguousarray(pixels)):
            raise ImageIOError(f"cannot write {path}: {out.geterror() or oiio.geterror()}")
    finally:
        out.close()


def write_exr(path, image, metadata: dict | None = None, *, half: bool = False) -> None:
    """Write (H, W, 1|3|4) linear values to an OpenEXR file, row 0 at the top.

    32-bit float channels (``half=True``: 16-bit half), ZIP compression, channels Y / RGB / RGBA.
    ``metadata`` entries become string attributes of the header (numbers as ``str(v)``; read
    them back with :func:`read_metadata`). Non-finite values are written as they are.
    """
    a = _as_hwc(image).astype(np.float32, copy=False)
    attrs = {"compression": "zip", "oiio:ColorSpace": "lin_rec709"}
    for k, v in (metadata or {}).items():
        if v is not None:
            attrs[str(k)] = v
    _write(path, a, "half" if half else "float", attrs)


def write_hdr(path, image) -> None:
    """Write (H, W, 3) linear values to a Radiance RGBE ``.hdr`` file, row 0 at the top.

    RGBE shares one exponent per pixel: each channel is exact to about 1/256 of the pixel's
    largest channel (under 1 % for greyish light, coarser for a dim channel next to a bright
    one). Negative values become 0."""
    a = _as_hwc(image)[..., :3].astype(np.float32, copy=False)
    if a.shape[2] != 3:
        a = np.repeat(a[..., :1], 3, axis=2)
    _write(path, np.maximum(a, 0.0), "float", {})


def write_png(path, image) -> None:
    """Write display-referred (H, W, 1|3|4) values in [0, 1] as an 8-bit PNG (clipped, rounded).

    The values are stored as given: apply the view transform (or sRGB encoding) before.
    """
    a = _as_hwc(image).astype(np.float64)
    a = np.where(np.isfinite(a), a, 0.0)
    u8 = np.rint(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
    _write(path, u8, "uint8", {})


def _open(path):
    oiio = _oiio()
    path = os.fspath(path)
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise ImageIOError(f"cannot read {path}: {oiio.geterror()}")
    return oiio, inp


def read_image(path) -> np.ndarray:
    """(H, W, C) float32 of an image file, row 0 at the top, values as stored (EXR / HDR: linear;
    8-bit formats scaled to [0, 1], no colour transform)."""
    oiio, inp = _open(path)
    try:
        spec = inp.spec()
        a = inp.read_image(format=oiio.FLOAT)
        if a is None:
            raise ImageIOError(f"cannot read {os.fspath(path)}: {inp.geterror()}")
    finally:
        inp.close()
    a = np.asarray(a, np.float32)
    return a.reshape(spec.height, spec.width, spec.nchannels).copy()


def read_metadata(path) -> dict:
    """The header attributes of an image file as {name: value} (strings stay strings)."""
    _, inp = _open(path)
    try:
        spec = inp.spec()
        return {p.name: p.value for p in spec.extra_attribs}
    finally:
        inp.close()
