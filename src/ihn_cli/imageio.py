"""Reading and writing images (written through :func:`ihn_cli.atomic.atomic_write`).

Images are numpy arrays:

* ``(H, W)`` gray, or ``(H, W, 3)`` RGB, or ``(H, W, 4)`` RGBA, in RGB order (never BGR);
* dtype ``uint8``, or ``uint16`` for 16-bit PNG / TIFF (kept at full depth).

Every failure on input is an :class:`~ihn_cli.errors.InputError`, every failure on output an
:class:`~ihn_cli.errors.OutputError`, each with a one-line message that names the file.
This module does not import torch.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import struct
import sys
import warnings
import zlib
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from PIL import Image, ImageOps

from .atomic import atomic_write, check_destination, check_writable
from .errors import InputError, OutputError, one_line, shown, stat_or_none

__all__ = [
    "MAX_PIXELS",
    "MIN_SIZE",
    "JPEG_SLACK",
    "WRITE_EXTENSIONS",
    "read_image",
    "write_image",
    "check_output_path",
    "read_image_reduced",
    "read_image_and_working_copy",
    "reduce_image",
    "reduced_size",
    "to_rgb_float",
    "to_uint8_rgb",
    "image_size",
]

#: Images with more pixels than this are refused before decoding (decompression bombs).
MAX_PIXELS = 100_000_000

#: Images narrower or shorter than this many pixels are refused.
MIN_SIZE = 2

#: :func:`read_image_reduced`: a JPEG is decoded at the smallest DCT scale whose long side is at
#: least this share of the working size (several times cheaper than a whole decode and a shrink,
#: for a copy at most 10 % smaller).
JPEG_SLACK = 0.9

#: File extensions :func:`write_image` understands, mapped to the OpenCV encoder extension.
WRITE_EXTENSIONS = {
    ".png": ".png",
    ".jpg": ".jpg",
    ".jpeg": ".jpg",
    ".tif": ".tiff",
    ".tiff": ".tiff",
    ".webp": ".webp",
    ".bmp": ".bmp",
}

# Formats that keep 16 bits per sample when written.
_SIXTEEN_BIT_EXTS = {".png", ".tiff"}
# Formats that can store an alpha channel.
_ALPHA_EXTS = {".png", ".tiff", ".webp", ".bmp"}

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


# --------------------------------------------------------------------------------------------
# Reading


def read_image(path, *, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Read an image file into an array.

    Args:
        path: a file path (str or PathLike), ``"-"`` for standard input, or the encoded file
            contents as ``bytes`` / ``bytearray`` / ``memoryview``.
        max_pixels: refuse images with more than this many pixels, checked from the header
            before any pixel data is decoded.
    Returns:
        ``(H, W)`` gray, ``(H, W, 3)`` RGB or ``(H, W, 4)`` RGBA, dtype ``uint8`` or ``uint16``,
        with the EXIF orientation applied (so ``H, W`` are as the image is meant to be seen).
        Palette images become RGB (RGBA if they have transparency), gray+alpha becomes RGBA,
        CMYK / YCbCr / LAB become RGB, 1-bit becomes 0/255 gray, 32-bit integer and float
        images become ``uint16`` (kept as is when the values already lie in ``[0, 65535]``
        (integers) or ``[0, 1]`` (floats, scaled by 65535); otherwise min..max is stretched).
        Multi-frame files give their first frame.
    Raises:
        InputError: missing file, a directory, unreadable, empty, not an image, truncated or
            corrupt, smaller than 2x2, or more than ``max_pixels`` pixels.
    """
    data, name = _read_bytes(path)
    return _decode(data, name, max_pixels)[0]


def reduced_size(wh: tuple[int, int], max_side: int) -> tuple[int, int]:
    """``(w, h)`` shrunk so that the long side is at most ``max_side`` (the aspect kept, each side
    rounded, at least 1); as it is when it already fits."""
    w, h = wh
    if max(w, h) <= max_side:
        return w, h
    f = max_side / max(w, h)
    return max(1, round(w * f)), max(1, round(h * f))


def read_image_reduced(path, max_side: int, *, max_pixels: int = MAX_PIXELS) -> tuple[np.ndarray, tuple[int, int]]:
    """Read an image at a working resolution: its long side at most ``max_side`` pixels.

    For large photos that are aligned but never written at full size: a JPEG is decoded at
    1/2, 1/4 or 1/8 scale directly (libjpeg's DCT scaling, through Pillow's ``draft``), so its
    full-size pixels are never held, at the smallest scale whose long side is at least
    :data:`JPEG_SLACK` of ``max_side`` (shrunk to ``max_side`` where it is larger); other formats
    are decoded, shrunk (area averaging) and the full-size array freed at once.

    Args:
        path: as :func:`read_image`.
        max_side: the long side of the answer, at most (a smaller image is returned as it is).
    Returns:
        ``(image, full_wh)``: the image as :func:`read_image` gives it, at
        ``reduced_size(full_wh, max_side)`` (a JPEG possibly smaller, above), and ``(w, h)`` of the
        full image (EXIF orientation applied).
    Raises:
        InputError: as :func:`read_image`.
    """
    data, name = _read_bytes(path)
    arr, full_wh = _decode(data, name, max_pixels, max_side=max_side)
    return arr, full_wh


def read_image_and_working_copy(path, max_side: int | None, *,
                                max_pixels: int = MAX_PIXELS) -> tuple[np.ndarray, np.ndarray]:
    """``(image, working_copy)``: the image at its own size (as :func:`read_image`) and the copy
    :func:`read_image_reduced` gives for ``max_side`` (the same pixels as without the full image:
    a large JPEG decoded a second time at its reduced DCT scale), the file read once.
    ``working_copy`` is ``image`` itself where it fits ``max_side`` (or ``max_side`` is None)."""
    data, name = _read_bytes(path)
    full, _ = _decode(data, name, max_pixels)
    if max_side is None or max(image_size(full)) <= max_side:
        return full, full
    if data[:3] == b"\xff\xd8\xff":  # a JPEG: its working copy is decoded at a reduced scale
        work, _ = _decode(data, name, max_pixels, max_side=max_side)
        return full, work
    return full, reduce_image(full, max_side)


def _read_bytes(path) -> tuple[bytes, str]:
    if isinstance(path, (bytes, bytearray, memoryview)):
        data, name = bytes(path), "<bytes>"
    elif isinstance(path, str) and path == "-":
        name = "<stdin>"
        try:
            data = sys.stdin.buffer.read()
        except (OSError, AttributeError, ValueError) as e:
            raise InputError(f"cannot read image from standard input: {one_line(e)}") from None
    else:
        p = Path(os.fspath(path))
        name = str(p)
        if stat_or_none(p, name, InputError) is None:
            raise InputError(f"image not found: '{name}'")
        if p.is_dir():
            raise InputError(f"'{name}' is a directory, not an image")
        try:
            data = p.read_bytes()
        except PermissionError:
            raise InputError(f"cannot read '{name}': permission denied") from None
        except OSError as e:
            raise InputError(f"cannot read '{name}': {e.strerror or one_line(e)}") from None
    if not data:
        raise InputError(f"'{name}' is empty, not an image")
    return data, name


def _decode(data: bytes, name: str, max_pixels: int, max_side: int | None = None):
    """``(array, full_wh)``: the decoded image (shrunk to ``max_side`` when given) and its full size."""
    arr, full_wh = _decode_full(data, name, max_pixels, max_side)
    if max_side is not None and max(image_size(arr)) > max_side:
        arr = _resize_to(arr, reduced_size(full_wh, max_side))
    return np.ascontiguousarray(arr), full_wh


def _resize_to(arr: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    if image_size(arr) == tuple(wh):
        return arr
    return cv2.resize(np.ascontiguousarray(arr), tuple(wh), interpolation=cv2.INTER_AREA)


def reduce_image(img: np.ndarray, max_side: int) -> np.ndarray:
    """An image array shrunk (area averaging) so that its long side is at most ``max_side``;
    the array itself when it already fits. Same dtype and channels."""
    return _resize_to(np.asarray(img), reduced_size(image_size(img), max_side))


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
            if data.startswith(_MAGIC) or (data[:4] == b"RIFF" and data[8:12] == b"WEBP"):
                raise InputError(f"'{name}' is truncated or corrupt: cannot read its header")
            # Not a format Pillow knows; OpenCV reads a few more (EXR, HDR, PFM, ...). Here the
            # size can only be checked after decoding (OpenCV has its own pixel limit).
            arr = _decode_cv2(data)
            if arr is None:
                raise InputError(f"'{name}' is not an image (unrecognised format)")
            _check_size(arr.shape[1], arr.shape[0], name, max_pixels)
            return arr, image_size(arr)

        w, h = im.size
        _check_size(w, h, name, max_pixels)
        full_wh = (h, w) if _orientation(im) in (5, 6, 7, 8) else (w, h)
        if max_side is not None and im.format == "JPEG":
            # libjpeg decodes straight at the smallest of 1/1, 1/2, 1/4, 1/8 that still covers
            # JPEG_SLACK of the working size (draft's size is in stored, not EXIF-rotated,
            # orientation): a 4000 px photo at 1/2 for 2048 px, not whole and then shrunk.
            sw, sh = reduced_size((w, h), max_side)
            with contextlib.suppress(*_DECODE_ERRORS):
                im.draft(im.mode, (max(1, math.ceil(sw * JPEG_SLACK)), max(1, math.ceil(sh * JPEG_SLACK))))

        if _pillow_loses_bits(im, data):
            arr = _decode_cv2(data)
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
                    arr = _decode_cv2(data)
                if arr is None:
                    raise InputError(f"'{name}' is truncated or corrupt: {one_line(e)}") from None
                arr = _apply_orientation(arr, _orientation(im))
            else:
                arr = _pil_to_array(_exif_transpose(im))

    if max_side is None:
        _check_size(arr.shape[1], arr.shape[0], name, max_pixels)
        full_wh = image_size(arr)
    return arr, full_wh


def _check_size(w: int, h: int, name: str, max_pixels: int) -> None:
    if w * h > max_pixels:
        raise InputError(f"'{name}' is too large: {w}x{h} is {w * h} pixels, more than the limit of {max_pixels}")
    if w < MIN_SIZE or h < MIN_SIZE:
        raise InputError(f"'{name}' is too small: {w}x{h} pixels (at least {MIN_SIZE}x{MIN_SIZE} needed)")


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


def _decode_cv2(data: bytes) -> np.ndarray | None:
    """Decode with OpenCV, unchanged depth and channels, RGB order; None when it cannot."""
    with _quiet_cv2():
        try:
            arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error:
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
    return _to_integer_image(np.ascontiguousarray(arr))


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
    by 65535); anything else is stretched from its min..max to 0..65535 (non-finite -> 0).
    """
    if arr.dtype in (np.uint8, np.uint16):
        return arr
    if arr.dtype == np.bool_:
        return arr.astype(np.uint8) * 255
    a = arr.astype(np.float64)
    finite = np.isfinite(a)
    a = np.where(finite, a, 0.0)
    lo, hi = (a[finite].min(), a[finite].max()) if finite.any() else (0.0, 0.0)
    if np.issubdtype(arr.dtype, np.integer) and lo >= 0 and hi <= 65535:
        return a.astype(np.uint16)
    if np.issubdtype(arr.dtype, np.floating) and lo >= 0 and hi <= 1:
        return np.round(a * 65535).astype(np.uint16)
    if hi <= lo:
        return np.zeros(arr.shape, np.uint16)
    return np.round((a - lo) / (hi - lo) * 65535).astype(np.uint16)


# --------------------------------------------------------------------------------------------
# Conversions


def _check_array(img, what: str = "image") -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] in (1, 2, 3, 4):
        pass
    elif a.ndim != 2:
        raise InputError(f"{what} must be HxW or HxWxC with C in 1..4, got shape {a.shape}")
    if a.size == 0:
        raise InputError(f"{what} is empty (shape {a.shape})")
    return a


def _rgb_channels(a: np.ndarray) -> np.ndarray:
    """(H, W) / (H, W, 1..4) -> (H, W, 3): gray replicated, alpha dropped."""
    if a.ndim == 2:
        return np.repeat(a[:, :, None], 3, axis=2)
    c = a.shape[2]
    if c <= 2:  # gray, gray + alpha
        return np.repeat(a[:, :, :1], 3, axis=2)
    return a[:, :, :3]


def to_rgb_float(img) -> np.ndarray:
    """An image as ``(H, W, 3)`` float32 RGB in ``[0, 1]``.

    uint8 is divided by 255, uint16 by 65535, bool gives 0/1, floats are clipped to ``[0, 1]``
    (non-finite -> 0). Gray is replicated to 3 channels and alpha is dropped.
    """
    a = _rgb_channels(_check_array(img))
    if a.dtype == np.uint8:
        out = a.astype(np.float32) / 255.0
    elif a.dtype == np.uint16:
        out = a.astype(np.float32) / 65535.0
    elif a.dtype == np.bool_:
        out = a.astype(np.float32)
    elif np.issubdtype(a.dtype, np.floating):
        out = np.clip(np.nan_to_num(a.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0), 0.0, 1.0)
    else:
        raise InputError(f"unsupported image dtype {a.dtype} (expected uint8, uint16 or float)")
    return np.ascontiguousarray(out, dtype=np.float32)


def _as_uint8(a: np.ndarray) -> np.ndarray:
    """Any supported dtype -> uint8 with the same shape (uint16 / 257, floats in [0, 1] x 255)."""
    if a.dtype == np.uint8:
        return a
    if a.dtype == np.uint16:
        return np.round(a / 257.0).astype(np.uint8)
    if a.dtype == np.bool_:
        return a.astype(np.uint8) * 255
    if np.issubdtype(a.dtype, np.floating):
        f = np.clip(np.nan_to_num(a.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0), 0.0, 1.0)
        return np.round(f * 255.0).astype(np.uint8)
    raise InputError(f"unsupported image dtype {a.dtype} (expected uint8, uint16 or float)")


def to_uint8_rgb(img) -> np.ndarray:
    """An image as ``(H, W, 3)`` uint8 RGB (for rendering): gray replicated, alpha dropped,
    uint16 divided by 257 (65535 -> 255), floats in ``[0, 1]`` scaled by 255."""
    return np.ascontiguousarray(_as_uint8(_rgb_channels(_check_array(img))))


def image_size(img) -> tuple[int, int]:
    """``(w, h)`` of an ``(H, W[, C])`` image."""
    shape = np.shape(img)
    return int(shape[1]), int(shape[0])


# --------------------------------------------------------------------------------------------
# Writing


def _supported() -> str:
    return ", ".join(WRITE_EXTENSIONS)


def check_output_path(path) -> None:
    """Refuse, before any work, an image output path that :func:`write_image` would refuse.

    Checks the extension (one of :data:`WRITE_EXTENSIONS`, case-insensitive), then the place
    with :func:`check_writable`. Writing can still fail later (a full disk, a folder removed
    meanwhile); this catches what can be seen up front.

    Raises:
        OutputError: with the same one-line message :func:`write_image` would give.
    """
    p = Path(os.fspath(path))
    _check_extension(p)
    check_writable(p)


def _check_extension(p: Path) -> None:
    if p.suffix.lower() not in WRITE_EXTENSIONS:
        what = f"extension '{p.suffix}'" if p.suffix else "no extension"
        raise OutputError(f"cannot write {shown(str(p))}: unknown image format ({what}); supported: {_supported()}")


def write_image(path, img, *, quality: int = 95) -> None:
    """Write an image atomically; the format comes from the extension.

    Args:
        path: the output file; its extension (case-insensitive) picks the format, one of
            ``.png .jpg .jpeg .tif .tiff .webp .bmp``.
        img: ``(H, W)``, ``(H, W, 1|3|4)`` in RGB(A) order, uint8 or uint16 (bool and floats in
            ``[0, 1]`` are written as uint8).
        quality: JPEG quality (1..100). WebP is written lossless.
    uint16 is kept by PNG and TIFF and reduced to 8 bits elsewhere; alpha is dropped for JPEG.
    The file is written to a temporary file in the same directory and renamed over ``path``,
    so a failure leaves no partial file and an existing ``path`` untouched.

    Raises:
        OutputError: unknown extension (refused before anything is written), a bad image,
            a missing or unwritable directory, or an encoder failure.
    """
    p = Path(os.fspath(path))
    _check_extension(p)
    check_destination(p)
    enc = WRITE_EXTENSIONS[p.suffix.lower()]
    try:
        a = _check_array(img)
    except InputError as e:
        raise OutputError(f"cannot write '{p}': {e.message}") from None

    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    elif a.ndim == 3 and a.shape[2] == 2:  # gray + alpha -> RGBA
        a = np.dstack([a[:, :, 0]] * 3 + [a[:, :, 1]])
    if a.dtype != np.uint16 or enc not in _SIXTEEN_BIT_EXTS:
        try:
            a = _as_uint8(a)
        except InputError as e:
            raise OutputError(f"cannot write '{p}': {e.message}") from None
    if a.ndim == 3 and a.shape[2] == 4 and enc not in _ALPHA_EXTS:
        a = a[:, :, :3]
    a = np.ascontiguousarray(a)

    if enc == ".webp":
        data = _encode_webp(p, a)
    else:
        data = _encode_cv2(p, enc, a, quality)
    with atomic_write(p, "wb") as f:
        f.write(data)


def _encode_webp(p: Path, a: np.ndarray) -> bytes:
    """Lossless WebP via Pillow, which (unlike OpenCV) keeps the colour of fully transparent pixels."""
    buf = io.BytesIO()
    try:
        Image.fromarray(a).save(buf, "WEBP", lossless=True, exact=True)
    except (OSError, ValueError) as e:
        raise OutputError(f"cannot write '{p}': encoding failed ({one_line(e)})") from None
    return buf.getvalue()


def _encode_cv2(p: Path, enc: str, a: np.ndarray, quality: int) -> bytes:
    """Encode with OpenCV (which keeps uint16 for PNG / TIFF); ``a`` is RGB(A) and goes in as BGR(A)."""
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR if a.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if enc == ".jpg" else []
    try:
        with _quiet_cv2():
            ok, buf = cv2.imencode(enc, a, params)
    except cv2.error as e:
        raise OutputError(f"cannot write '{p}': encoding failed ({one_line(e).split(' error: ')[-1]})") from None
    if not ok:
        raise OutputError(f"cannot write '{p}': encoding failed")
    return buf.tobytes()
