"""The photometric agreement that the full-resolution refinement's guard and its choice among
candidates use: the mean NCC between the warped source and the target over a set of cells.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel to a target pixel;
pixel centres at integer coordinates; images ``(h, w)`` float32 gray, the frame of ``tgt_H_src``.
"""

from __future__ import annotations

import numpy as np

from .. import geometry as geo
from .cells import MAX_PATCHES, PATCH, choose_cells, crop_cells, prefilter, sample, texture, wh

__all__ = ["agreement", "agreement_scorer", "agreement_centres", "cell_agreement"]


def cell_agreement(src: np.ndarray, tgt: np.ndarray, tgt_H_src, centres: np.ndarray, patch: int) -> float:
    """The mean NCC between ``src`` seen through ``tgt_H_src`` and ``tgt`` over the ``patch``-cells
    centred at ``centres`` (``(K, 2)``, target pixels); a cell outside either image counts as 0."""
    h, w = tgt.shape
    if len(centres) == 0:
        return 0.0
    cells = np.round(np.asarray(centres) - 0.5 * (patch - 1)).astype(int)
    a = sample(src, geo.invert(np.asarray(tgt_H_src, np.float64)), cells, patch).reshape(len(cells), -1)
    inside = (cells[:, 0] >= 0) & (cells[:, 1] >= 0) & (cells[:, 0] + patch <= w) & (cells[:, 1] + patch <= h)
    inside &= np.isfinite(a).all(axis=1)
    if not inside.any():
        return 0.0
    b = crop_cells(tgt, cells[inside], patch).astype(np.float64).reshape(int(inside.sum()), -1)
    a = a[inside].astype(np.float64)
    a -= a.mean(axis=1, keepdims=True)
    b -= b.mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    values = np.where(den > 1e-12, (a * b).sum(axis=1) / np.maximum(den, 1e-300), 0.0)
    return float(values.sum() / len(cells))


def agreement_centres(tgt: np.ndarray, tex: np.ndarray, patch: int, max_cells: int) -> np.ndarray:
    """:func:`agreement`'s cells: ``(K, 2)`` centres of the ``patch``-cells of ``tgt`` (prefiltered)
    with the most texture ``tex`` (:func:`ihn_cli.fullres.cells.texture` of it), at most
    ``max_cells``, spread."""
    return choose_cells(tex, patch, 0, wh(tgt), None, None, max_cells) + 0.5 * (patch - 1)


def agreement_scorer(src: np.ndarray, tgt: np.ndarray, patch: int = PATCH, max_cells: int = MAX_PATCHES):
    """:func:`agreement` for many estimates of one pair: ``score(tgt_H_src) -> float``, the images
    prefiltered and the cells chosen once."""
    s, t = prefilter(src), prefilter(tgt)
    centres = agreement_centres(t, texture(t, patch), patch, max_cells)
    return lambda tgt_H_src: cell_agreement(s, t, tgt_H_src, centres, patch)


def agreement(src: np.ndarray, tgt: np.ndarray, tgt_H_src, patch: int = PATCH, max_cells: int = MAX_PATCHES) -> float:
    """How well ``tgt_H_src`` explains the pair, comparable between estimates: the mean NCC
    (:func:`cell_agreement`, prefiltered) over one fixed set of cells, the target's most textured
    (at most ``max_cells``, spread), whatever the estimate; a cell that the estimate maps outside the
    source counts as 0. ``src``, ``tgt``: ``(h, w)`` float32 gray, the frame of ``tgt_H_src``."""
    return agreement_scorer(src, tgt, patch, max_cells)(tgt_H_src)
