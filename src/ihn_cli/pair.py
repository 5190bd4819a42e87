"""A pair prepared once for every stage: the images' working copies, their gray copies, their
sizes, and the way back to the images' own pixels.

Large images are aligned on *working copies* whose long side is at most ``max_side``
(:data:`ihn_cli.pipeline.DEFAULT_MAX_SIDE` by default, ``Pipeline.max_side``). Every answer is then
re-expressed between the images' *own* frames (:meth:`Pair.to_full`), so that the caller never
sees a working size. The library and ``ihn align`` share this code: the same image gives the same
working copy whichever calls it (:func:`load_image`).

Conventions are :mod:`ihn_cli.geometry`'s: sizes ``(w, h)``, ``tgt_H_src`` maps a source pixel to a
target pixel, pixel centres at integer coordinates.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from . import geometry as geo
from .errors import InputError
from .pipeline import DEFAULT_MAX_SIDE

__all__ = ["DEFAULT_MAX_SIDE", "Image", "load_image", "Pair", "prepare_pair"]

@dataclass(frozen=True)
class Image:
    """An image on its way into the aligner.

    Attributes:
        work: the working copy, as read (gray, RGB or RGBA; uint8, uint16 or float), its long
            side at most the ``max_side`` it was loaded with.
        full_wh: ``(w, h)`` of the image itself: the frame the answers are given in.
        full: the image at its own size where the caller needs it (to write a warp of it), else
            None; ``work`` itself when the image was not reduced.
    """

    work: np.ndarray = field(repr=False)
    full_wh: tuple[int, int]
    full: np.ndarray | None = field(default=None, repr=False)

    @property
    def work_wh(self) -> tuple[int, int]:
        return int(self.work.shape[1]), int(self.work.shape[0])

    @property
    def reduced(self) -> bool:
        return self.work_wh != tuple(self.full_wh)


def load_image(img, max_side: int | None, *, keep_full: bool = False, what: str = "image") -> Image:
    """An :class:`Image` with its long side at most ``max_side`` (None: as it is).

    Args:
        img: a path (``"-"`` for standard input), an image array of any size and dtype, or an
            :class:`Image` (reduced further where it is larger than ``max_side``).
        max_side: the working copy's long side, at most.
        keep_full: keep the image at its own size too (``Image.full``), for writing.
        what: ``source`` or ``target``, for error messages.
    A path is read by :func:`ihn_cli.imageio.read_image_reduced` (a large JPEG decoded at a
    reduced DCT scale), so that the working copy is the same with or without ``keep_full``.
    Raises InputError for an unreadable file or an array that is not an image.
    """
    from . import imageio

    if isinstance(img, Image):
        if max_side is None or max(img.work_wh) <= max_side:
            return img
        return Image(imageio.reduce_image(img.work, max_side), tuple(img.full_wh), img.full)
    if isinstance(img, (str, Path)):
        if keep_full:
            full, work = imageio.read_image_and_working_copy(img, max_side)
            return Image(work, imageio.image_size(full), full)
        if max_side is None:
            arr = imageio.read_image(img)
            return Image(arr, imageio.image_size(arr), arr)
        work, full_wh = imageio.read_image_reduced(img, max_side)
        return Image(work, tuple(full_wh), work if imageio.image_size(work) == tuple(full_wh) else None)
    if not isinstance(img, np.ndarray):
        raise InputError(f"the {what} image must be a path or a numpy array, not {type(img).__name__}")
    if img.ndim not in (2, 3):
        raise InputError(f"{what}: expected an image array (H, W), (H, W, 3) or (H, W, 4), got shape {img.shape}")
    work = img if max_side is None else imageio.reduce_image(img, max_side)
    return Image(work, imageio.image_size(img), img)


def _rgb(img: np.ndarray, what: str) -> np.ndarray:
    """An image array -> ``(h, w, 3)`` float32 RGB in [0, 1]; bad arrays -> InputError naming ``what``."""
    from .imageio import MIN_SIZE, to_rgb_float

    try:
        rgb = to_rgb_float(img)
    except InputError as e:
        raise InputError(f"{what}: {e.message}", hint=e.hint) from None
    h, w = rgb.shape[:2]
    if h < MIN_SIZE or w < MIN_SIZE:
        raise InputError(f"{what}: image is too small ({w}x{h}); it must be at least {MIN_SIZE}x{MIN_SIZE}")
    return rgb


@dataclass
class Pair:
    """One pair on its way through the aligner, prepared once and handed to every stage.

    Attributes:
        index: its position in the caller's list.
        src, tgt: ``(h, w, 3)`` float32 RGB in [0, 1], the working copies.
        src_full_wh, tgt_full_wh: ``(w, h)`` of the images themselves.
        pre: the feature start's ``tgt_H_src`` (working frames) that pre-warps the source, or None.
        init: the result's ``init`` record (see :class:`ihn_cli.result.AlignResult`), once known.
        result: the answer so far in the working frames; None until the network has answered.
        network_error: why the network's first answer was unusable, where the refinement's other
            candidates may still answer (the result then holds the network's frame change alone).
        own_s: seconds spent on this pair alone (the stages that run pair by pair).
    ``src_gray``, ``tgt_gray`` (``(h, w)`` float32) are made on first use and kept.
    """

    index: int
    src: np.ndarray = field(repr=False)
    tgt: np.ndarray = field(repr=False)
    src_full_wh: tuple[int, int] = (0, 0)
    tgt_full_wh: tuple[int, int] = (0, 0)
    pre: np.ndarray | None = field(default=None, repr=False)
    init: dict | None = None
    result: object | None = None
    network_error: Exception | None = None
    own_s: float = 0.0

    @property
    def src_wh(self) -> tuple[int, int]:
        return int(self.src.shape[1]), int(self.src.shape[0])

    @property
    def tgt_wh(self) -> tuple[int, int]:
        return int(self.tgt.shape[1]), int(self.tgt.shape[0])

    @cached_property
    def src_gray(self) -> np.ndarray:
        return cv2.cvtColor(self.src, cv2.COLOR_RGB2GRAY)

    @cached_property
    def tgt_gray(self) -> np.ndarray:
        return cv2.cvtColor(self.tgt, cv2.COLOR_RGB2GRAY)

    @property
    def reduced(self) -> bool:
        return (self.src_wh, self.tgt_wh) != (tuple(self.src_full_wh), tuple(self.tgt_full_wh))

    def to_full(self, result):
        """``result`` (an :class:`ihn_cli.result.AlignResult` between the working copies) between
        the images' own frames: the homography (:func:`ihn_cli.geometry.resize_H`), the sizes,
        the mask at the source's own size, the forward-backward error in the target's own pixels.
        ``result`` itself when nothing was reduced."""
        if not self.reduced:
            return result
        src_wh, tgt_wh = tuple(self.src_full_wh), tuple(self.tgt_full_wh)
        H = geo.normalize(geo.resize_H(result.tgt_H_src, self.src_wh, src_wh, self.tgt_wh, tgt_wh))
        conf = result.confidence
        if conf is not None and conf.fb_error_px is not None:
            conf = dataclasses.replace(conf, fb_error_px=conf.fb_error_px * max(tgt_wh) / max(self.tgt_wh))
        mask = result.mask
        if mask is not None:
            mask = np.clip(cv2.resize(mask, src_wh, interpolation=cv2.INTER_LINEAR), 0.0, 1.0).astype(np.float32)
        return dataclasses.replace(result, tgt_H_src=H, src_wh=src_wh, tgt_wh=tgt_wh, confidence=conf, mask=mask)


def prepare_pair(index: int, src: Image, tgt: Image) -> Pair:
    """Two loaded images -> a :class:`Pair` (RGB float32 working copies); bad arrays -> InputError."""
    return Pair(index, _rgb(src.work, "source"), _rgb(tgt.work, "target"), tuple(src.full_wh), tuple(tgt.full_wh))
