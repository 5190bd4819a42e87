"""Image arrays converted for the network and for rendering: float RGB, 8-bit RGB, sizes."""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["to_rgb_float", "to_uint8_rgb", "image_size", "check_array", "as_uint8"]


def check_array(img, what: str = "image") -> np.ndarray:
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
    a = _rgb_channels(check_array(img))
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


def as_uint8(a: np.ndarray) -> np.ndarray:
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
    return np.ascontiguousarray(as_uint8(_rgb_channels(check_array(img))))


def image_size(img) -> tuple[int, int]:
    """``(w, h)`` of an ``(H, W[, C])`` image."""
    shape = np.shape(img)
    return int(shape[1]), int(shape[0])
