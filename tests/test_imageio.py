"""Tests for ihn_cli.imageio (reading every format / mode, errors, writing) and ihn_cli.atomic."""

from __future__ import annotations

import io
import os
import struct
import sys
import tempfile
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image, ImageOps

from ihn_cli import decoding, imageio
from ihn_cli.errors import InputError, OutputError
from ihn_cli.atomic import atomic_write
from ihn_cli.imageio import (
    check_output_path,
    image_size,
    read_image,
    to_rgb_float,
    to_uint8_rgb,
    write_image,
)

RNG = np.random.default_rng(1234)


def rgb8(h=20, w=30):
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def rgba8(h=20, w=30):
    return RNG.integers(0, 256, (h, w, 4), dtype=np.uint8)


def gray8(h=20, w=30):
    return RNG.integers(0, 256, (h, w), dtype=np.uint8)


def u16(shape):
    return RNG.integers(0, 65536, shape, dtype=np.uint16)


def png_chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def png_header_only(w: int, h: int) -> bytes:
    """A PNG claiming w x h RGB pixels but holding only 10 bytes of pixel data."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", zlib.compress(b"\0" * 10))


def no_temp_files(directory) -> bool:
    return not [n for n in os.listdir(directory) if n.endswith(".tmp")]


# --------------------------------------------------------------------------------------------
# Reading: formats and modes


@pytest.mark.parametrize("fmt,ext", [("PNG", "png"), ("TIFF", "tif"), ("BMP", "bmp"), ("WEBP", "webp")])
def test_read_lossless_rgb_formats_exact(tmp_path, fmt, ext):
    a = rgb8()
    p = tmp_path / f"a.{ext}"
    Image.fromarray(a).save(p, fmt, **({"lossless": True} if fmt == "WEBP" else {}))
    r = read_image(p)
    assert r.dtype == np.uint8 and r.shape == (20, 30, 3)
    np.testing.assert_array_equal(r, a)


def test_read_jpeg_rgb_close(tmp_path):
    a = np.zeros((32, 48, 3), np.uint8)
    a[:, :, 0] = 200  # smooth content so JPEG is accurate
    a[:, :, 1] = np.linspace(0, 255, 48, dtype=np.uint8)[None]
    p = tmp_path / "a.jpg"
    Image.fromarray(a).save(p, "JPEG", quality=95)
    r = read_image(str(p))
    assert r.shape == (32, 48, 3) and r.dtype == np.uint8
    assert np.abs(r.astype(int) - a).mean() < 3
    assert r[..., 0].mean() > r[..., 2].mean() + 150  # RGB order, not BGR


def test_read_gray_and_rgba_png(tmp_path):
    g, c = gray8(), rgba8()
    Image.fromarray(g).save(tmp_path / "g.png")
    Image.fromarray(c).save(tmp_path / "c.png")
    rg = read_image(tmp_path / "g.png")
    rc = read_image(tmp_path / "c.png")
    assert rg.shape == (20, 30) and rg.dtype == np.uint8
    np.testing.assert_array_equal(rg, g)
    assert rc.shape == (20, 30, 4)
    np.testing.assert_array_equal(rc, c)


@pytest.mark.parametrize("ext", ["png", "tif"])
def test_read_16bit_gray_kept(tmp_path, ext):
    a = u16((20, 30))
    p = tmp_path / f"a.{ext}"
    assert cv2.imwrite(str(p), a)
    r = read_image(p)
    assert r.dtype == np.uint16 and r.shape == (20, 30)
    np.testing.assert_array_equal(r, a)


@pytest.mark.parametrize("ext", ["png", "tif"])
@pytest.mark.parametrize("channels", [3, 4])
def test_read_16bit_colour_kept_in_rgb_order(tmp_path, ext, channels):
    a = u16((20, 30, channels))  # RGB(A)
    bgr = a[:, :, [2, 1, 0, 3][:channels]]
    p = tmp_path / f"a.{ext}"
    assert cv2.imwrite(str(p), bgr)
    r = read_image(p)
    assert r.dtype == np.uint16 and r.shape == (20, 30, channels)
    np.testing.assert_array_equal(r, a)


def test_read_palette_with_and_without_transparency(tmp_path):
    idx = RNG.integers(0, 4, (10, 12), dtype=np.uint8)
    palette = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]], np.uint8)
    im = Image.fromarray(idx, "P")
    im.putpalette(palette.ravel().tolist())
    im.save(tmp_path / "p.png")
    r = read_image(tmp_path / "p.png")
    assert r.shape == (10, 12, 3)
    np.testing.assert_array_equal(r, palette[idx])

    im.save(tmp_path / "pt.png", transparency=1)  # palette index 1 is transparent
    rt = read_image(tmp_path / "pt.png")
    assert rt.shape == (10, 12, 4)
    np.testing.assert_array_equal(rt[..., :3], palette[idx])
    np.testing.assert_array_equal(rt[..., 3], np.where(idx == 1, 0, 255))


def test_read_la_becomes_rgba(tmp_path):
    g, al = gray8(), gray8()
    Image.fromarray(np.dstack([g, al]), "LA").save(tmp_path / "la.png")
    r = read_image(tmp_path / "la.png")
    assert r.shape == (20, 30, 4)
    for c in range(3):
        np.testing.assert_array_equal(r[..., c], g)
    np.testing.assert_array_equal(r[..., 3], al)


def test_read_cmyk_becomes_rgb(tmp_path):
    im = Image.fromarray(rgb8()).convert("CMYK")
    im.save(tmp_path / "c.tif")
    r = read_image(tmp_path / "c.tif")
    assert r.shape == (20, 30, 3) and r.dtype == np.uint8
    np.testing.assert_array_equal(r, np.asarray(im.convert("RGB")))


def test_read_bilevel_is_0_255(tmp_path):
    bits = RNG.integers(0, 2, (10, 12)).astype(bool)
    Image.fromarray(bits).save(tmp_path / "b.png")
    r = read_image(tmp_path / "b.png")
    assert r.dtype == np.uint8 and r.shape == (10, 12)
    np.testing.assert_array_equal(r, bits * 255)


def test_read_int32_and_float_tiff_become_uint16(tmp_path):
    ints = RNG.integers(0, 65536, (10, 12)).astype(np.int32)
    Image.fromarray(ints, "I").save(tmp_path / "i.tif")
    r = read_image(tmp_path / "i.tif")
    assert r.dtype == np.uint16
    np.testing.assert_array_equal(r, ints)

    big = np.arange(120, dtype=np.int32).reshape(10, 12) * 100_000  # out of uint16 range: stretched
    Image.fromarray(big, "I").save(tmp_path / "big.tif")
    rb = read_image(tmp_path / "big.tif")
    assert rb.dtype == np.uint16 and rb.min() == 0 and rb.max() == 65535

    f = RNG.random((10, 12)).astype(np.float32)
    Image.fromarray(f, "F").save(tmp_path / "f.tif")
    rf = read_image(tmp_path / "f.tif")
    assert rf.dtype == np.uint16
    np.testing.assert_array_equal(rf, np.round(f.astype(np.float64) * 65535).astype(np.uint16))


def test_read_exif_rotated_jpeg_is_transposed(tmp_path):
    a = np.zeros((20, 30, 3), np.uint8)  # h=20, w=30
    a[:10, :15] = 255  # bright top-left quadrant
    ex = Image.Exif()
    ex[0x0112] = 6  # "rotate 90 degrees clockwise to display"
    Image.fromarray(a).save(tmp_path / "r.jpg", "JPEG", exif=ex, quality=95)
    r = read_image(tmp_path / "r.jpg")
    assert r.shape == (30, 20, 3)  # width and height swapped
    assert image_size(r) == (20, 30)
    # Rotating clockwise moves the top-left quadrant to the top-right.
    assert r[:15, 10:].mean() > 200 and r[:15, :10].mean() < 50


@pytest.mark.parametrize("orientation", range(1, 9))
def test_apply_orientation_matches_pillow(tmp_path, orientation):
    a = rgb8(5, 7)
    ex = Image.Exif()
    ex[0x0112] = orientation
    Image.fromarray(a).save(tmp_path / "o.png", exif=ex)
    expected = np.asarray(ImageOps.exif_transpose(Image.open(tmp_path / "o.png")))
    np.testing.assert_array_equal(decoding._apply_orientation(a, orientation), expected)
    np.testing.assert_array_equal(read_image(tmp_path / "o.png"), expected)


def test_exif_orientation_applied_on_16bit_opencv_path():
    a = u16((6, 9, 3))
    ok, buf = cv2.imencode(".png", a[:, :, ::-1])
    data = buf.tobytes()
    ex = Image.Exif()
    ex[0x0112] = 8
    # Insert an eXIf chunk right after IHDR (8 signature + 25 IHDR bytes).
    data = data[:33] + png_chunk(b"eXIf", ex.tobytes()) + data[33:]
    r = read_image(data)
    assert r.dtype == np.uint16 and r.shape == (9, 6, 3)
    np.testing.assert_array_equal(r, np.rot90(a, 1))


def test_read_from_bytes_and_stdin(tmp_path, monkeypatch):
    a = rgb8()
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "PNG")
    data = buf.getvalue()
    np.testing.assert_array_equal(read_image(data), a)
    np.testing.assert_array_equal(read_image(bytearray(data)), a)

    class FakeStdin:
        buffer = io.BytesIO(data)

    monkeypatch.setattr(sys, "stdin", FakeStdin())
    np.testing.assert_array_equal(read_image("-"), a)


# --------------------------------------------------------------------------------------------
# Reading: errors


def assert_one_line(excinfo, name):
    msg = str(excinfo.value)
    assert "\n" not in msg and name in msg


def test_missing_file(tmp_path):
    p = tmp_path / "nope.png"
    with pytest.raises(InputError, match="image not found") as e:
        read_image(p)
    assert_one_line(e, str(p))


def test_directory(tmp_path):
    with pytest.raises(InputError, match="is a directory") as e:
        read_image(tmp_path)
    assert_one_line(e, str(tmp_path))


def test_not_an_image_and_empty(tmp_path):
    p = tmp_path / "notes.png"
    p.write_text("hello, I am not a picture\n")
    with pytest.raises(InputError, match="is not an image") as e:
        read_image(p)
    assert_one_line(e, str(p))
    q = tmp_path / "empty.jpg"
    q.write_bytes(b"")
    with pytest.raises(InputError, match="is empty"):
        read_image(q)


@pytest.mark.parametrize("fmt", ["PNG", "JPEG", "TIFF", "BMP"])
def test_truncated_image(tmp_path, fmt):
    buf = io.BytesIO()
    Image.fromarray(RNG.integers(0, 256, (64, 64, 3), dtype=np.uint8)).save(buf, fmt)
    data = buf.getvalue()
    p = tmp_path / f"cut.{fmt.lower()}"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated or corrupt") as e:
        read_image(p)
    assert_one_line(e, str(p))


def test_truncated_header_is_corrupt_not_unknown(tmp_path):
    buf = io.BytesIO()
    Image.fromarray(rgb8()).save(buf, "PNG")
    p = tmp_path / "head.png"
    p.write_bytes(buf.getvalue()[:30])
    with pytest.raises(InputError, match="truncated or corrupt"):
        read_image(p)


@pytest.mark.parametrize("shape", [(1, 1), (1, 5), (5, 1)])
def test_too_small(tmp_path, shape):
    p = tmp_path / "tiny.png"
    Image.fromarray(np.zeros(shape, np.uint8)).save(p)
    with pytest.raises(InputError, match="too small") as e:
        read_image(p)
    assert_one_line(e, str(p))


def test_too_large_checked_before_decoding(tmp_path, monkeypatch):
    p = tmp_path / "a.png"
    Image.fromarray(rgb8(64, 64)).save(p)

    def no_decode(self, *args, **kwargs):
        raise AssertionError("pixel data was decoded")

    monkeypatch.setattr(Image.Image, "load", no_decode)
    monkeypatch.setattr(decoding, "_decode_cv2", no_decode)
    with pytest.raises(InputError, match=r"too large: 64x64 is 4096 pixels, more than the limit of 4000") as e:
        read_image(p, max_pixels=4000)
    assert_one_line(e, str(p))


def test_decompression_bomb_header_only(tmp_path):
    # 12000 x 9000 = 108 M pixels > MAX_PIXELS, with almost no pixel data: refused from the
    # header (decoding would instead report truncation, as it does for a small one).
    p = tmp_path / "bomb.png"
    p.write_bytes(png_header_only(12000, 9000))
    with pytest.raises(InputError, match="too large: 12000x9000 is 108000000 pixels"):
        read_image(p)
    small = tmp_path / "small.png"
    small.write_bytes(png_header_only(300, 200))
    with pytest.raises(InputError, match="truncated or corrupt"):
        read_image(small)
    with pytest.raises(InputError, match="too large: 300x200"):
        read_image(small, max_pixels=50_000)
    # Past Pillow's own hard limit its DecompressionBombError is turned into the same error.
    q = tmp_path / "bigger.png"
    q.write_bytes(png_header_only(20000, 20000))
    with pytest.raises(InputError, match="too large"):
        read_image(q)
    assert imageio.MAX_PIXELS == 100_000_000


# --------------------------------------------------------------------------------------------
# Conversions


def test_to_rgb_float_and_uint8():
    g = np.array([[0, 255], [51, 102]], np.uint8)
    f = to_rgb_float(g)
    assert f.shape == (2, 2, 3) and f.dtype == np.float32
    np.testing.assert_allclose(f[..., 1], g / 255.0, atol=1e-7)
    a16 = np.array([[0, 65535], [257, 32768]], np.uint16)
    np.testing.assert_allclose(to_rgb_float(a16)[..., 2], a16 / 65535.0, atol=1e-7)
    rgba = rgba8(3, 4)
    np.testing.assert_array_equal(to_uint8_rgb(rgba), rgba[..., :3])
    np.testing.assert_allclose(to_rgb_float(rgba), rgba[..., :3] / 255.0, atol=1e-7)
    np.testing.assert_array_equal(to_uint8_rgb(a16)[..., 0], [[0, 255], [1, 128]])
    np.testing.assert_array_equal(to_uint8_rgb(g), np.dstack([g, g, g]))
    assert image_size(np.zeros((5, 7, 3))) == (7, 5)
    with pytest.raises(InputError):
        to_rgb_float(np.zeros((2, 2, 5), np.uint8))


# --------------------------------------------------------------------------------------------
# Writing


@pytest.mark.parametrize("ext", ["png", "tif", "tiff", "bmp", "webp", "PNG"])
@pytest.mark.parametrize("kind", ["gray", "rgb", "rgba"])
def test_write_round_trip_lossless(tmp_path, ext, kind):
    a = {"gray": gray8, "rgb": rgb8, "rgba": rgba8}[kind]()
    p = tmp_path / f"out.{ext}"
    write_image(p, a)
    r = read_image(p)
    if kind == "gray" and r.ndim == 3:  # a format may store gray as RGB
        r = r[..., 0]
    np.testing.assert_array_equal(r, a)
    assert no_temp_files(tmp_path)


@pytest.mark.parametrize("ext", ["jpg", "jpeg"])
def test_write_jpeg_close_and_alpha_dropped(tmp_path, ext):
    a = np.zeros((16, 24, 4), np.uint8)
    a[..., 0] = 220
    a[..., 3] = 255
    p = tmp_path / f"o.{ext}"
    write_image(p, a)
    r = read_image(p)
    assert r.shape == (16, 24, 3)
    assert np.abs(r.astype(int) - a[..., :3]).max() <= 3


@pytest.mark.parametrize("ext", ["png", "tif"])
@pytest.mark.parametrize("shape", [(12, 10), (12, 10, 3), (12, 10, 4)])
def test_write_16bit_kept(tmp_path, ext, shape):
    a = u16(shape)
    p = tmp_path / f"o.{ext}"
    write_image(p, a)
    r = read_image(p)
    assert r.dtype == np.uint16
    np.testing.assert_array_equal(r, a)


def test_write_16bit_to_8bit_format(tmp_path):
    a = u16((12, 10, 3))
    write_image(tmp_path / "o.bmp", a)
    r = read_image(tmp_path / "o.bmp")
    assert r.dtype == np.uint8
    np.testing.assert_array_equal(r, np.round(a / 257.0).astype(np.uint8))


def test_write_unknown_extension_refused_before_writing(tmp_path):
    for name in ["o.gif2", "o"]:
        with pytest.raises(OutputError, match=r"unknown image format.*supported: \.png, \.jpg") as e:
            write_image(tmp_path / name, rgb8())
        assert "\n" not in str(e.value)
    assert os.listdir(tmp_path) == []


def test_write_bad_paths(tmp_path):
    with pytest.raises(OutputError, match="does not exist"):
        write_image(tmp_path / "missing" / "o.png", rgb8())
    (tmp_path / "afile").write_bytes(b"x")
    with pytest.raises(OutputError, match="not a directory"):
        write_image(tmp_path / "afile" / "o.png", rgb8())
    (tmp_path / "d.png").mkdir()
    with pytest.raises(OutputError, match="is a directory"):
        write_image(tmp_path / "d.png", rgb8())
    with pytest.raises(OutputError, match="shape"):
        write_image(tmp_path / "o.png", np.zeros((4, 4, 7), np.uint8))


def test_check_output_path_says_what_write_image_says(tmp_path):
    (tmp_path / "afile").write_bytes(b"x")
    (tmp_path / "d.png").mkdir()
    cases = {
        "o.xyz": "unknown image format (extension '.xyz'); supported: .png, .jpg, .jpeg, .tif, .tiff, .webp, .bmp",
        "o": "unknown image format (no extension); supported: .png, .jpg, .jpeg, .tif, .tiff, .webp, .bmp",
        "missing/o.png": f"directory '{tmp_path / 'missing'}' does not exist",
        "afile/o.png": f"'{tmp_path / 'afile'}' is not a directory",
        "d.png": "it is a directory",
    }
    for name, why in cases.items():
        target = tmp_path / name
        with pytest.raises(OutputError) as checked:
            check_output_path(str(target))
        assert str(checked.value) == f"cannot write '{target}': {why}"
        with pytest.raises(OutputError) as written:
            write_image(target, rgb8())
        assert str(written.value) == str(checked.value)
    assert sorted(os.listdir(tmp_path)) == ["afile", "d.png"]  # nothing was written
    # Fine paths pass (the file need not exist; an existing one may be replaced), and write.
    for name in ["new.PNG", "o.jpeg", "afile.tif"]:
        assert check_output_path(tmp_path / name) is None
    (tmp_path / "old.png").write_bytes(b"x")
    check_output_path(tmp_path / "old.png")
    write_image(tmp_path / "old.png", rgb8())
    assert read_image(tmp_path / "old.png").shape == (20, 30, 3)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root ignores permissions")
def test_write_unwritable_directory(tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    try:
        with pytest.raises(OutputError, match="permission denied"):
            write_image(d / "o.png", rgb8())
    finally:
        d.chmod(0o700)


def test_write_permission_denied_simulated(tmp_path, monkeypatch):
    # The same path as above for root, who is never refused by chmod.
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(OutputError, match="permission denied"):
        write_image(tmp_path / "o.png", rgb8())
    assert os.listdir(tmp_path) == []


def test_failed_encode_leaves_existing_file_untouched(tmp_path):
    p = tmp_path / "o.webp"
    p.write_bytes(b"old contents")
    with pytest.raises(OutputError, match="cannot write"):
        write_image(p, np.zeros((2, 17000, 3), np.uint8))  # wider than WebP allows
    assert p.read_bytes() == b"old contents"
    assert no_temp_files(tmp_path)


def test_failed_rename_leaves_no_temp_file(tmp_path, monkeypatch):
    p = tmp_path / "o.png"
    p.write_bytes(b"old")

    def broken_replace(a, b):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OutputError, match="No space left"):
        write_image(p, rgb8())
    assert p.read_bytes() == b"old"
    assert no_temp_files(tmp_path)


def test_atomic_write_success_and_failure(tmp_path):
    p = tmp_path / "data.json"
    with atomic_write(p, "w") as f:
        f.write('{"a": 1}')
        assert not p.exists()  # nothing visible until the block ends
    assert p.read_text() == '{"a": 1}'

    with pytest.raises(RuntimeError):
        with atomic_write(p, "w") as f:
            f.write("half")
            raise RuntimeError("boom")
    assert p.read_text() == '{"a": 1}'
    assert no_temp_files(tmp_path)

    with pytest.raises(OutputError, match="disk on fire"):
        with atomic_write(p) as f:
            raise OSError("disk on fire")
    assert p.read_text() == '{"a": 1}'
    assert no_temp_files(tmp_path)


def test_atomic_write_keeps_or_sets_permissions(tmp_path):
    p = tmp_path / "w.bin"
    with atomic_write(p) as f:
        f.write(b"\x00\x01")
    umask = os.umask(0)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600
    p.chmod(0o640)
    with atomic_write(p) as f:
        f.write(b"\x02")
    assert p.stat().st_mode & 0o777 == 0o640
    assert p.read_bytes() == b"\x02"


def test_reduced_jpeg_decoded_at_the_dct_scale_near_the_working_size(tmp_path):
    rng = np.random.default_rng(0)
    rgb = cv2.GaussianBlur(rng.integers(0, 256, (300, 400, 3), dtype=np.uint8), (0, 0), 2)
    path = tmp_path / "p.jpg"
    Image.fromarray(rgb).save(path, quality=95)
    # 1/2 scale (200x150) covers 90 % of 210 px: decoded at it, not whole and shrunk.
    img, wh = imageio.read_image_reduced(path, 210)
    assert img.shape == (150, 200, 3) and wh == (400, 300)
    half = Image.open(path)
    half.draft("RGB", (200, 150))
    np.testing.assert_array_equal(img, np.asarray(half.convert("RGB")))
    # 90 % of 230 px is more than 1/2 scale: the whole image, shrunk to 230 px.
    img, wh = imageio.read_image_reduced(path, 230)
    assert img.shape == (172, 230, 3) and wh == (400, 300)
    png = tmp_path / "p.png"
    Image.fromarray(rgb).save(png)
    assert imageio.read_image_reduced(png, 210)[0].shape == (158, 210, 3)  # other formats: exactly
