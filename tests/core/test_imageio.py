"""core.imageio: exact linear EXR round trips (no sRGB encoding, row 0 at the top), metadata as
string attributes, PNG quantisation, RGBE precision, and a clear error without OpenImageIO.

OpenImageIO comes from Blender: the fixture exposes it from the bpy module when bpy is
installed (core never does) and skips otherwise.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from core import imageio
from core.scene import SceneError


@pytest.fixture(scope="module")
def oiio():
    try:
        import bpy
    except ImportError:
        bpy = None
    if bpy is not None:
        bpy.utils.expose_bundled_modules()
    return pytest.importorskip("OpenImageIO")


def asymmetric(h=5, w=7, c=3):
    """An image whose every pixel differs, with the values of the known EXR gotcha (4.0 and
    0.571 became 1.825 and 0.781 through Blender's Image.save), HDR and tiny values."""
    rng = np.random.default_rng(3)
    a = rng.uniform(0.0, 2.0, (h, w, c)).astype(np.float32)
    a[0, 0] = (4.0, 0.571, 1e-4, 0.25)[:c]           # top-left
    a[h - 1, w - 1] = (1000.0, 0.0, 0.5, 1.0)[:c]    # bottom-right
    return a


def test_exr_float_round_trip_is_bit_exact(oiio, tmp_path):
    for c in (1, 3, 4):
        a = asymmetric(c=c)
        assert a[0, 0, 0] == 4.0
        p = tmp_path / f"a{c}.exr"
        imageio.write_exr(p, a)
        b = imageio.read_image(p)
        assert b.shape == a.shape and b.dtype == np.float32
        assert np.array_equal(a, b)                      # no transform, no reordering
    assert b[0, 0, 0] == 4.0 and b[0, 0, 1] == np.float32(0.571)


def test_exr_rows_top_first_and_linear_as_oiio_sees_them(oiio, tmp_path):
    a = asymmetric()
    p = tmp_path / "rows.exr"
    imageio.write_exr(p, a)
    inp = oiio.ImageInput.open(str(p))
    spec = inp.spec()
    raw = np.asarray(inp.read_image(format=oiio.FLOAT)).reshape(5, 7, 3)
    inp.close()
    assert (spec.width, spec.height, spec.nchannels) == (7, 5, 3)
    assert list(spec.channelnames) == ["R", "G", "B"]
    assert str(spec.format) == "float"
    # OIIO's scanline 0 is the top of the image (EXR increasingY, display window at the origin)
    np.testing.assert_array_equal(raw[0, 0], [4.0, np.float32(0.571), np.float32(1e-4)])
    np.testing.assert_array_equal(raw[4, 6], [1000.0, 0.0, 0.5])


def test_exr_as_blender_reads_it(oiio, tmp_path):
    """Blender's own loader sees the same values at the same place (row 0 = top)."""
    bpy = pytest.importorskip("bpy")
    a = asymmetric(c=4)
    a[..., 3] = 1.0
    p = tmp_path / "blender.exr"
    imageio.write_exr(p, a)
    img = bpy.data.images.load(str(p))
    try:
        img.colorspace_settings.is_data = True
        w, h = img.size
        px = np.empty(w * h * img.channels, np.float32)
        img.pixels.foreach_get(px)
        got = px.reshape(h, w, img.channels)[::-1]         # Blender's rows are bottom-up
    finally:
        bpy.data.images.remove(img)
    assert got.shape == (5, 7, 4)
    np.testing.assert_allclose(got, a, rtol=1e-6, atol=0)


def test_exr_half(oiio, tmp_path):
    a = asymmetric()
    p = tmp_path / "h.exr"
    imageio.write_exr(p, a, half=True)
    b = imageio.read_image(p)
    inp = oiio.ImageInput.open(str(p))
    assert str(inp.spec().format) == "half"
    inp.close()
    # half: 11 significant bits -> relative error <= 2^-11 for normal numbers
    np.testing.assert_allclose(b, a, rtol=2.0 ** -11, atol=6.1e-5 * 2.0 ** -10)
    assert b[0, 0, 0] == 4.0


def test_exr_metadata_are_string_attributes(oiio, tmp_path):
    p = tmp_path / "m.exr"
    imageio.write_exr(p, np.ones((2, 3, 3)), {"radiosity:method": "F", "radiosity:elements": 1234,
                                             "radiosity:seconds": 1.5, "skipped": None})
    md = imageio.read_metadata(p)
    assert md["radiosity:method"] == "F"
    assert md["radiosity:elements"] == "1234" and isinstance(md["radiosity:elements"], str)
    assert md["radiosity:seconds"] == "1.5"
    assert "skipped" not in md
    inp = oiio.ImageInput.open(str(p))
    assert inp.spec().getattribute("radiosity:method") == "F"
    inp.close()


def test_png_quantises_display_values(oiio, tmp_path):
    a = np.zeros((2, 4, 3))
    a[0] = [[0.0, 0.5, 1.0], [1.5, -0.2, 0.2], [np.nan, 0.002, 0.998], [1 / 255, 2 / 255, 0.7]]
    a[1] = 0.25
    p = tmp_path / "d.png"
    imageio.write_png(p, a)
    inp = oiio.ImageInput.open(str(p))
    assert str(inp.spec().format) == "uint8"
    inp.close()
    b = imageio.read_image(p) * 255.0
    expect = np.rint(np.clip(np.nan_to_num(a, nan=0.0), 0, 1) * 255)
    np.testing.assert_allclose(b, expect, atol=1e-3)
    assert b[0, 0, 1] == pytest.approx(128.0, abs=1e-3)         # 0.5 -> 127.5 -> 128


def test_hdr_rgbe_precision(oiio, tmp_path):
    rng = np.random.default_rng(5)
    a = rng.uniform(0.2, 3.0, (6, 6, 3)).astype(np.float32)
    a[0, 0] = (4.0, 0.571, 0.0)
    p = tmp_path / "r.hdr"
    imageio.write_hdr(p, a)
    b = imageio.read_image(p)[..., :3]
    assert b.shape == a.shape
    # one shared exponent per pixel: error below 1/128 of the pixel's largest channel
    # (mantissas are truncated to 8 bits with an exponent chosen so the max is in [128, 256))
    err = np.abs(b - a).max(axis=2) / a.max(axis=2)
    assert err.max() < 1.0 / 128, err.max()
    assert b[0, 0, 0] == 4.0 and abs(b[0, 0, 1] - 0.571) < 4.0 / 128


def test_bad_shape_and_unwritable_path_raise_scene_errors(oiio, tmp_path):
    with pytest.raises(imageio.ImageIOError, match="must be"):
        imageio.write_exr(tmp_path / "x.exr", np.zeros((4, 4, 2)))
    with pytest.raises(SceneError, match="cannot write"):
        imageio.write_exr(tmp_path / "no" / "such" / "dir" / "x.exr", np.zeros((4, 4, 3)))
    with pytest.raises(SceneError, match="cannot read"):
        imageio.read_image(tmp_path / "missing.exr")


def test_missing_openimageio_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "OpenImageIO", None)      # import raises ImportError
    assert not imageio.available()
    with pytest.raises(imageio.ImageIOError, match="expose_bundled_modules") as e:
        imageio.write_exr(tmp_path / "x.exr", np.zeros((2, 2, 3)))
    assert isinstance(e.value, SceneError)
    with pytest.raises(imageio.ImageIOError, match="OpenImageIO is not available"):
        imageio.read_image(tmp_path / "x.exr")
    assert not (tmp_path / "x.exr").exists()
