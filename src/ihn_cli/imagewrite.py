"""Writing images, atomically (:func:`ihn_cli.atomic.atomic_write`): PNG, JPEG, TIFF, WebP, BMP;
16 bits where the format keeps them. Every failure is an :class:`~ihn_cli.errors.OutputError`."""

from __future__ import annotations

import io
import os
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from .atomic import atomic_write, check_destination, check_writable
from .decoding import _quiet_cv2
from .errors import InputError, OutputError, one_line, shown
from .pixels import as_uint8, check_array

__all__ = ["WRITE_EXTENSIONS", "write_image", "check_output_path"]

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
        a = check_array(img)
    except InputError as e:
        raise OutputError(f"cannot write '{p}': {e.message}") from None

    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    elif a.ndim == 3 and a.shape[2] == 2:  # gray + alpha -> RGBA
        a = np.dstack([a[:, :, 0]] * 3 + [a[:, :, 1]])
    if a.dtype != np.uint16 or enc not in _SIXTEEN_BIT_EXTS:
        try:
            a = as_uint8(a)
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
