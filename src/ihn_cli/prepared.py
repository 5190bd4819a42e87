"""A pair's data made once for every refinement run on it, and the start the refinements share.

The refinements (:func:`ihn_cli.refine.refine_ecc`, :func:`ihn_cli.fullres.refine_fullres`) and the
choice among candidates (:mod:`ihn_cli.fullres.restart`) run many times on one pair, from many
starts. What depends only on the images (the gray working copies at a long side, a pyramid's
levels, the cells an agreement is measured on) is made once, on a :class:`PreparedPair`, and
handed to every run. :func:`begin` is the one preamble of a refinement: the start normalised, the
images' sizes, the working copies, the divergence limit, the clock and the result's constructor.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel that shows it; pixel centres at integer coordinates; sizes ``(w, h)``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from . import geometry as geo
from .photometric import gray_float

__all__ = ["Begun", "PreparedPair", "begin"]

log = logging.getLogger("ihn_cli")


class PreparedPair:
    """Two images and what is derived from them alone, each made on first use and kept.

    Args:
        src_img, tgt_img: the images at their own size (any layout ``to_rgb_float`` takes, or
            ``(h, w)`` float32 gray in [0, 1]); ``src_wh``, ``tgt_wh`` are their sizes.
    """

    def __init__(self, src_img, tgt_img):
        self.src_img, self.tgt_img = src_img, tgt_img
        self.src_wh = (int(np.shape(src_img)[1]), int(np.shape(src_img)[0]))
        self.tgt_wh = (int(np.shape(tgt_img)[1]), int(np.shape(tgt_img)[0]))
        self._made: dict = {}

    @classmethod
    def of(cls, src_img, tgt_img, prepared: PreparedPair | None) -> PreparedPair:
        """``prepared`` where given (it must hold these images), else a new one of them."""
        if prepared is None:
            return cls(src_img, tgt_img)
        if prepared.src_img is not src_img or prepared.tgt_img is not tgt_img:
            raise ValueError("the prepared pair holds other images")
        return prepared

    def made(self, key, make):
        """``make()``'s value, made once per ``key`` (hashable; name what it is, e.g. with the module)."""
        if key not in self._made:
            self._made[key] = make()
        return self._made[key]

    def gray(self, max_side: int | None) -> tuple[np.ndarray, np.ndarray]:
        """``(src, tgt)`` ``(h, w)`` float32 gray in [0, 1], each shrunk to a long side of at most
        ``max_side`` (:func:`ihn_cli.photometric.gray_float`)."""
        return self.made(("gray", max_side), lambda: (gray_float(self.src_img, max_side)[0],
                                                      gray_float(self.tgt_img, max_side)[0]))


@dataclass
class Begun:
    """A refinement's start (:func:`begin`): ``H0`` the start normalised, the images' sizes, their
    gray working copies ``src_g``, ``tgt_g``, the divergence limit in target pixels, the clock."""

    H0: np.ndarray
    src_wh: tuple[int, int]
    tgt_wh: tuple[int, int]
    src_g: np.ndarray
    tgt_g: np.ndarray
    max_shift_px: float
    t0: float
    what: str
    result_type: type

    def done(self, H, refined: bool, status: str, detail: str, **fields):
        """The result (of ``result_type``: a :class:`ihn_cli.refine.RefineResult`), timed from the start."""
        if not refined:
            log.debug("%s not kept: %s", self.what, detail)
        return self.result_type(H, refined, status, detail, elapsed_ms=(time.perf_counter() - self.t0) * 1000.0,
                                **fields)


def begin(prepared: PreparedPair, tgt_H_src, *, max_side: int | None, max_shift_px: float | None,
          max_shift_model_px: float, what: str, result_type: type) -> Begun:
    """What every refinement does first: ``tgt_H_src`` normalised (a singular start is not warned
    about: the refinement refuses it), the working copies at ``max_side``, and the divergence
    limit (``max_shift_px``, or ``max_shift_model_px`` px of the network's 128 frame scaled to the
    target's long side)."""
    t0 = time.perf_counter()
    with np.errstate(all="ignore"):
        H0 = geo.normalize(np.asarray(tgt_H_src, np.float64))
    src_g, tgt_g = prepared.gray(max_side)
    if max_shift_px is None:
        max_shift_px = max_shift_model_px * max(prepared.tgt_wh) / 128.0
    return Begun(H0, prepared.src_wh, prepared.tgt_wh, src_g, tgt_g, float(max_shift_px), t0, what, result_type)
