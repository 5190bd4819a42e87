"""Reading and writing images: the readers here, decoding in :mod:`ihn_cli.decoding`, writing in
:mod:`ihn_cli.imagewrite` (atomic), conversions in :mod:`ihn_cli.pixels`; their public names
are all importable from here.

Images are numpy arrays:

* ``(H, W)`` gray, or ``(H, W, 3)`` RGB, or ``(H, W, 4)`` RGBA, in RGB order (never BGR);
* dtype ``uint8``, or ``uint16`` for 16-bit PNG / TIFF (kept at full depth).

Every failure on input is an :class:`~ihn_cli.errors.InputError`, every failure on output an
:class:`~ihn_cli.errors.OutputError`, each with a one-line message that names the file.
This module does not import torch.
"""

from __future__ import annotations

import numpy as np

from .decoding import JPEG_SLACK, MIN_SIZE, decode, read_bytes, reduced_size, resize_to
from .imagewrite import WRITE_EXTENSIONS, check_output_path, write_image
from .limits import MAX_IMAGE_BYTES, MAX_PIXELS
from .pixels import image_size, to_rgb_float, to_uint8_rgb

__all__ = [
    "MAX_PIXELS",
    "MAX_IMAGE_BYTES",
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
        InputError: missing file, a directory, not a regular file (a FIFO, a device), unreadable,
            over :data:`~ihn_cli.limits.MAX_IMAGE_BYTES` bytes, empty, not an image, truncated or
            corrupt, smaller than 2x2, more than ``max_pixels`` pixels, or too large to decode in
            the memory available.
    """
    data, name = read_bytes(path)
    return decode(data, name, max_pixels)[0]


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
        InputError: as :func:`read_image`; also an image whose short side would shrink below 2 px.
    """
    data, name = read_bytes(path)
    arr, full_wh = decode(data, name, max_pixels, max_side=max_side)
    return arr, full_wh


def read_image_and_working_copy(path, max_side: int | None, *,
                                max_pixels: int = MAX_PIXELS) -> tuple[np.ndarray, np.ndarray]:
    """``(image, working_copy)``: the image at its own size (as :func:`read_image`) and the copy
    :func:`read_image_reduced` gives for ``max_side`` (the same pixels as without the full image:
    a large JPEG decoded a second time at its reduced DCT scale), the file read once.
    ``working_copy`` is ``image`` itself where it fits ``max_side`` (or ``max_side`` is None)."""
    data, name = read_bytes(path)
    full, _ = decode(data, name, max_pixels)
    if max_side is None or max(image_size(full)) <= max_side:
        return full, full
    if data[:3] == b"\xff\xd8\xff":  # a JPEG: its working copy is decoded at a reduced scale
        work, _ = decode(data, name, max_pixels, max_side=max_side)
        return full, work
    return full, reduce_image(full, max_side)


def reduce_image(img: np.ndarray, max_side: int) -> np.ndarray:
    """An image array shrunk (area averaging) so that its long side is at most ``max_side``;
    the array itself when it already fits. Same dtype and channels."""
    return resize_to(np.asarray(img), reduced_size(image_size(img), max_side))
