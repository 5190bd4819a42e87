"""Decoding image files into arrays: formats, bit depths, EXIF orientation, size checks.

The readers of :mod:`ihn_cli.imageio` are built on :func:`read_bytes` and :func:`decode`; every
failure is an :class:`~ihn_cli.errors.InputError` with a one-line message that names the file.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import struct
import warnings
import zlib
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from PIL import Image, ImageOps

from .errors import InputError, one_line, shown, stat_or_none
from .limits import MAX_IMAGE_BYTES, MAX_PIXELS
from .pixels import image_size
from .textfiles import read_limited, read_stdin_limited

__all__ = ["MIN_SIZE", "JPEG_SLACK", "read_bytes", "decode", "reduced_size", "resize_to"]

#: Images narrower or shorter than this many pixels are refused.
MIN_SIZE = 2

#: :func:`read_image_reduced`: a JPEG is decoded at the smallest DCT scale whose long side is at
#: least this share of the working size (several times cheaper than a whole decode and a shrink,
#: for a copy at most 10 % smaller).
JPEG_SLACK = 0.9

# Errors Pillow raises on broken files (UnidentifiedImageError is an OSError).
_DECODE_ERRORS = (OSError, SyntaxError, ValueError, EOFError, IndexError, struct.error, zlib.error)

# Leading bytes of the formats Pillow always reads: a file that starts like one of these but
# cannot be read is corrupt, not "some other format".
_MAGIC = (
    b"\x89PNG\r\n\x1a\n",
    b"\xff\xd8\xff",
    b"II*\x00",
    b"MM\x00*",
    b"BM",
    b"GIF87a",
    b"GIF89a",
)
_TIFF_MAGIC = (b"II*\x00", b"MM\x00*")

# OpenCV's own pixel limit, read once at its first decode: ours, unless the environment sets one.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_PIXELS))


def reduced_size(wh: tuple[int, int], max_side: int) -> tuple[int, int]:
    """``(w, h)`` shrunk so that the long side is at most ``max_side`` (the aspect kept, each side
    rounded, at least 1); as it is when it already fits."""
    w, h = wh
    if max(w, h) <= max_side:
        return w, h
    f = max_side / max(w, h)
    return max(1, round(w * f)), max(1, round(h * f))


def read_bytes(path) -> tuple[bytes, str]:
    """The encoded bytes of an image and its name for messages, read within
    :data:`~ihn_cli.limits.MAX_IMAGE_BYTES` from a regular file or standard input."""
    if isinstance(path, (bytes, bytearray, memoryview)):
        data, name = bytes(path), "<bytes>"
    elif isinstance(path, str) and path == "-":
        name = "<stdin>"
        data = read_stdin_limited("image from standard input", MAX_IMAGE_BYTES)
    else:
        p = Path(os.fspath(path))
        name = str(p)
        if stat_or_none(p, name, InputError) is None:
            raise InputError(f"image not found: '{name}'")
        data = read_limited(p, shown(name), MAX_IMAGE_BYTES, missing=f"image not found: '{name}'",
                            directory=f"'{name}' is a directory, not an image", stdin_ok=True)
    if not data:
        raise InputError(f"'{name}' is empty, not an image")
    return data, name


def decode(data: bytes, name: str, max_pixels: int, max_side: int | None = None):
    """``(array, full_wh)``: the decoded image (shrunk to ``max_side`` when given) and its full size."""
    try:
        arr, full_wh = _decode_full(data, name, max_pixels, max_side)
    except MemoryError:
        raise InputError(f"'{name}' is too large to decode in the memory available here") from None
    if max_side is not None and max(image_size(arr)) > max_side:
        arr = resize_to(arr, reduced_size(full_wh, max_side))
    return np.ascontiguousarray(arr), full_wh


def resize_to(arr: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    if image_size(arr) == tuple(wh):
        return arr
    return cv2.resize(np.ascontiguousarray(arr), tuple(wh), interpolation=cv2.INTER_AREA)


def _decode_full(data: bytes, name: str, max_pixels: int, max_side: int | None):
    # Pillow warns about corrupt EXIF blocks and about large images; the size check below
    # replaces its bomb warning, and a bad EXIF block is not worth a message.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            im = Image.open(io.BytesIO(data))
        except Image.DecompressionBombError:
            # Pillow's own hard limit (twice Image.MAX_IMAGE_PIXELS), hit while reading the header.
            raise InputError(f"'{name}' is too large: more than {max_pixels} pixels (refusing to decode)") from None
        except _DECODE_ERRORS:
            im = None

        if im is None:
            tiff = data.startswith(_TIFF_MAGIC)
            if not tiff and (data.startswith(_MAGIC) or (data[:4] == b"RIFF" and data[8:12] == b"WEBP")):
                raise InputError(f"'{name}' is truncated or corrupt: cannot read its header")
            # Not a format Pillow knows, or a TIFF layout it lacks (float RGB); OpenCV reads a few
            # more (EXR, HDR, PFM, ...), with its pixel limit set to ours (OPENCV_IO_MAX_IMAGE_PIXELS).
            arr = _decode_cv2(data, name, max_pixels)
            if arr is None:
                if tiff:
                    raise InputError(f"'{name}' is truncated or corrupt: cannot read its header")
                raise InputError(f"'{name}' is not an image (unrecognised format)")
            _check_size(arr.shape[1], arr.shape[0], name, max_pixels, max_side)
            return arr, image_size(arr)

        w, h = im.size
        _check_size(w, h, name, max_pixels, max_side)
        full_wh = (h, w) if _orientation(im) in (5, 6, 7, 8) else (w, h)
        if max_side is not None and im.format == "JPEG":
            # libjpeg decodes straight at the smallest of 1/1, 1/2, 1/4, 1/8 that still covers
            # JPEG_SLACK of the working size (draft's size is in stored, not EXIF-rotated,
            # orientation): a 4000 px photo at 1/2 for 2048 px, not whole and then shrunk.
            sw, sh = reduced_size((w, h), max_side)
            with contextlib.suppress(*_DECODE_ERRORS):
                im.draft(im.mode, (max(1, math.ceil(sw * JPEG_SLACK)), max(1, math.ceil(sh * JPEG_SLACK))))

        if _pillow_loses_bits(im, data):
            arr = _decode_cv2(data, name, max_pixels)
            if arr is None:
                raise InputError(f"'{name}' is truncated or corrupt: cannot decode its pixels")
            arr = _apply_orientation(arr, _orientation(im))
        else:
            try:
                im.load()  # the full decode: this is where truncation shows up
            except Image.DecompressionBombError:
                raise InputError(f"'{name}' is too large: more than {max_pixels} pixels (refusing to decode)") from None
            except _DECODE_ERRORS as e:
                arr = None
                # Pillow lacks some TIFF layouts and codecs that OpenCV's libtiff reads.
                if im.format == "TIFF" and "truncated" not in str(e):
                    arr = _decode_cv2(data, name, max_pixels)
                if arr is None:
                    raise InputError(f"'{name}' is truncated or corrupt: {one_line(e)}") from None
                arr = _apply_orientation(arr, _orientation(im))
            else:
                arr = _pil_to_array(_exif_transpose(im))

    if max_side is None:
        _check_size(arr.shape[1], arr.shape[0], name, max_pixels)
        full_wh = image_size(arr)
    return arr, full_wh


def _check_size(w: int, h: int, name: str, max_pixels: int, max_side: int | None = None) -> None:
    if w * h > max_pixels:
        raise InputError(f"'{name}' is too large: {w}x{h} is {w * h} pixels, more than the limit of {max_pixels}")
    if w < MIN_SIZE or h < MIN_SIZE:
        raise InputError(f"'{name}' is too small: {w}x{h} pixels (at least {MIN_SIZE}x{MIN_SIZE} needed)")
    if max_side is not None and min(reduced_size((w, h), max_side)) < MIN_SIZE:
        rw, rh = reduced_size((w, h), max_side)
        raise InputError(f"'{name}' is too narrow: {w}x{h} pixels shrink to {rw}x{rh} at a long side of "
                         f"{max_side} (at least {MIN_SIZE}x{MIN_SIZE} needed)")


def _pillow_loses_bits(im: Image.Image, data: bytes) -> bool:
    """True for 16-bit colour PNG / TIFF, which Pillow reduces to 8 bits (it has no 16-bit RGB mode)."""
    if im.format == "PNG":
        # IHDR is always the first chunk: bit depth at byte 24, colour type at byte 25.
        return data[12:16] == b"IHDR" and data[24] == 16 and data[25] in (2, 4, 6)
    if im.format == "TIFF":
        tags = getattr(im, "tag_v2", {})
        bits = tags.get(258, 8)  # BitsPerSample
        bits = max(bits) if isinstance(bits, tuple) and bits else bits
        samples = tags.get(277, 1)  # SamplesPerPixel
        return isinstance(bits, int) and bits > 8 and samples > 1
    return False


@contextlib.contextmanager
def _quiet_cv2() -> Iterator[None]:
    """Silence OpenCV's own stderr logging (libtiff / libpng complaints) for the block."""
    log = getattr(getattr(cv2, "utils", None), "logging", None)
    if log is None:
        yield
        return
    old = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        log.setLogLevel(old)


def _decode_cv2(data: bytes, name: str, max_pixels: int) -> np.ndarray | None:
    """Decode with OpenCV, unchanged depth and channels, RGB order; None when it cannot.
    Raises InputError for an image over OpenCV's pixel limit (see OPENCV_IO_MAX_IMAGE_PIXELS above)."""
    with _quiet_cv2():
        try:
            arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error as e:
            if "MAX_IMAGE_PIXELS" in str(e):
                raise InputError(f"'{name}' is too large: more than {max_pixels} pixels (refusing to decode)") from None
            return None
    if arr is None or arr.size == 0:
        return None
    if arr.ndim == 3:
        c = arr.shape[2]
        if c == 1:
            arr = arr[:, :, 0]
        elif c == 2:  # gray + alpha
            arr = np.dstack([arr[:, :, 0]] * 3 + [arr[:, :, 1]])
        elif c == 3:
            arr = arr[:, :, ::-1]
        else:
            arr = arr[:, :, [2, 1, 0, 3]]
    return _to_integer_image(arr)


def _orientation(im: Image.Image) -> int:
    try:
        value = im.getexif().get(0x0112, 1)
    except _DECODE_ERRORS + (KeyError, TypeError):
        return 1
    return value if isinstance(value, int) and 1 <= value <= 8 else 1


def _apply_orientation(arr: np.ndarray, orientation: int) -> np.ndarray:
    """The numpy version of ``ImageOps.exif_transpose`` for EXIF orientation 1..8."""
    if orientation == 2:
        return arr[:, ::-1]
    if orientation == 3:
        return arr[::-1, ::-1]
    if orientation == 4:
        return arr[::-1]
    if orientation == 5:
        return arr.swapaxes(0, 1)
    if orientation == 6:
        return np.rot90(arr, -1)  # 90 degrees clockwise
    if orientation == 7:
        return arr[::-1, ::-1].swapaxes(0, 1)
    if orientation == 8:
        return np.rot90(arr, 1)  # 90 degrees counter-clockwise
    return arr


def _exif_transpose(im: Image.Image) -> Image.Image:
    try:
        out = ImageOps.exif_transpose(im)
    except _DECODE_ERRORS + (KeyError, TypeError):
        return im  # a broken EXIF block: use the pixels as stored
    return im if out is None else out


def _pil_to_array(im: Image.Image) -> np.ndarray:
    mode = im.mode
    if mode == "1":
        return np.asarray(im.convert("L"))
    if mode in ("L", "RGB", "RGBA"):
        return np.asarray(im)
    if mode in ("I;16", "I;16L", "I;16B", "I;16N"):
        return np.asarray(im).astype(np.uint16)
    if mode == "I" or mode == "F" or mode.startswith("I;"):
        return _to_integer_image(np.asarray(im))
    if mode == "P":
        return np.asarray(im.convert("RGBA" if "transparency" in im.info else "RGB"))
    if mode in ("LA", "La", "PA", "RGBa"):
        return np.asarray(im.convert("RGBA"))
    # CMYK, YCbCr, LAB, HSV, RGBX, ...
    return np.asarray(im.convert("RGB"))


def _to_integer_image(arr: np.ndarray) -> np.ndarray:
    """uint8 / uint16 as they are; bool as 0/255; other integers and floats as uint16.

    Integers already in [0, 65535] and floats in [0, 1] keep their meaning (floats are scaled
    by 65535); anything else is stretched from its min..max to 0..65535; non-finite values give 0.
    Converted in blocks of rows, so that the memory on top of the input is the uint16 answer
    (a 4000x4000 float RGB image takes 96 MB more, not several float64 copies).
    """
    if arr.dtype in (np.uint8, np.uint16):
        return np.ascontiguousarray(arr)
    if arr.dtype == np.bool_:
        return arr.astype(np.uint8) * 255
    rows = max(1, _BLOCK_ELEMENTS // max(1, arr[:1].size))
    blocks = [arr[i:i + rows] for i in range(0, arr.shape[0], rows)]
    floating = np.issubdtype(arr.dtype, np.floating)
    lo, hi = np.inf, -np.inf
    for b in blocks:
        finite = b[np.isfinite(b)] if floating else b
        if finite.size:
            lo, hi = min(lo, float(finite.min())), max(hi, float(finite.max()))
    if lo > hi:  # nothing finite
        lo = hi = 0.0
    if not floating and lo >= 0 and hi <= 65535:
        offset, scale = 0.0, 1.0
    elif floating and lo >= 0 and hi <= 1:
        offset, scale = 0.0, 65535.0
    elif hi <= lo:
        return np.zeros(arr.shape, np.uint16)
    else:
        offset, scale = lo, 65535.0 / (hi - lo)
    out = np.empty(arr.shape, np.uint16)
    for i, b in zip(range(0, arr.shape[0], rows), blocks):
        a = b.astype(np.float64)
        bad = ~np.isfinite(a)
        a -= offset
        a *= scale
        np.round(a, out=a)
        a[bad] = 0.0
        out[i:i + rows] = np.clip(a, 0, 65535)
    return out


# Elements converted at a time by _to_integer_image (32 MB of float64).
_BLOCK_ELEMENTS = 1 << 22
