"""The steps around the network, and their defaults: one place for the library and the CLI.

A :class:`Pipeline` says what runs for one pair besides the network's first pass:

* ``init``: ``identity`` (none), ``features`` (a SIFT + RANSAC estimate pre-warps the source; the
  network aligns the pre-warped pair; the two are composed) or ``auto`` (features only when they
  are confident and move a corner beyond most of the training range).
* ``passes``: network passes; each further pass aligns the source re-warped by the estimate so
  far and is kept only when it does not lower the photometric agreement.
* ``refine``: a key of :data:`REFINES`, run on the network's answer at the images' own resolution.
* ``confidence``: ``none``, ``fast`` (photometric agreement) or ``full`` (and the
  forward-backward error); it scores the answer and never changes it.
* ``max_side``: images with a longer side are aligned on working copies of this long side
  (:mod:`ihn_cli.pair`), the answer given in the images' own pixels; None: as they are.

:data:`DEFAULT` is what :meth:`ihn_cli.api.Aligner.align` and ``ihn align`` run unless told
otherwise: the most accurate answer the shipped models give at the images' own resolution (two
passes and the full-resolution refinement, :mod:`ihn_cli.fullres`), with a
confidence. :data:`NETWORK` is the network alone, what ``ihn bench`` times.

Nothing heavy is imported here (the CLI builds its options from it before any work).
"""

from __future__ import annotations

import numbers
from dataclasses import asdict, dataclass, replace

from .errors import InputError

__all__ = ["INITS", "REFINES", "SEARCHING_REFINES", "CONFIDENCES", "MAX_PASSES", "MAX_SIDES", "DEFAULT_MAX_SIDE", "Pipeline", "DEFAULT", "NETWORK"]

INITS = ("identity", "features", "auto")
CONFIDENCES = ("none", "fast", "full")
MAX_PASSES = 8
#: The working size's range, px of the long side (``max_side``).
MAX_SIDES = (128, 16384)
#: ``max_side``'s default (``--max-side``). Up to it the full-resolution refinement gains from
#: native detail; beyond it, on soft pixels, fewer cells have the texture it needs.
DEFAULT_MAX_SIDE = 2048


def _ecc(src_gray, tgt_gray, tgt_H_src, *, src_mask=None, network=None):
    from .refine import refine_ecc

    return refine_ecc(src_gray, tgt_gray, tgt_H_src, src_mask=src_mask)


def _fullres(src_gray, tgt_gray, tgt_H_src, *, src_mask=None, network=None):
    from .fullres import refine_or_restart

    # Things that moved are outliers: no mask needed. The network is one of the retries' starts.
    return refine_or_restart(src_gray, tgt_gray, tgt_H_src, network=network)


def _best(src_gray, tgt_gray, tgt_H_src, *, src_mask=None, network=None):
    from .fullres import refine_or_restart
    from .fullres.restart import ECC_NCC_TOLERANCE
    from .refine import refine_ecc

    def ecc(H, prepared, max_shift_px):  # ECC, unlike the full-resolution stage, needs the -mov mask
        return refine_ecc(src_gray, tgt_gray, H, src_mask=src_mask, max_shift_px=max_shift_px, prepared=prepared,
                          ncc_tolerance=ECC_NCC_TOLERANCE)

    return refine_or_restart(src_gray, tgt_gray, tgt_H_src, network=network, ecc=ecc)


#: Refinement modes: name -> ``f(src_gray, tgt_gray, tgt_H_src, *, src_mask=None, network=None) ->``
#: :class:`ihn_cli.refine.RefineResult` or :class:`ihn_cli.fullres.FullresResult` (images ``(h, w)``
#: float32 gray at their own size; the mask an -mov model's, at the source's size, or None;
#: ``network([tgt_H_src, ...]) -> [tgt_H_src or None, ...]`` one more network pass from each
#: estimate, in one forward, or None), or None for no refinement. ``fullres``: the full-resolution
#: stage and its candidates (:func:`ihn_cli.fullres.refine_or_restart`); ``best``: the same, and
#: ECC from the chosen answer where it applies, kept where the candidates' score does not go down.
#: A new mode is one line here; ``ihn align --refine`` and ``ihn compare``'s suffixes follow.
REFINES = {
    "none": None,
    "ecc": _ecc,
    "fullres": _fullres,
    "best": _best,
}


#: The refinements that try other starts than the network's answer: with them, a pair whose
#: network answer is unusable still gets an answer where another candidate gives one.
SEARCHING_REFINES = ("fullres", "best")


@dataclass(frozen=True)
class Pipeline:
    """What runs around the network for one pair (see the module's docstring)."""

    init: str = "identity"
    passes: int = 2
    refine: str = "best"
    confidence: str = "fast"
    max_side: int | None = DEFAULT_MAX_SIDE

    def __post_init__(self):
        for value, choices, what in ((self.init, INITS, "init"), (self.refine, tuple(REFINES), "refine"),
                                     (self.confidence, CONFIDENCES, "confidence")):
            if value not in choices:
                raise InputError(f"unknown {what} {value!r}", hint="use " + ", ".join(choices))
        p = self.passes
        if isinstance(p, bool) or not isinstance(p, numbers.Integral) or not 1 <= p <= MAX_PASSES:
            raise InputError(f"passes must be an integer from 1 to {MAX_PASSES}, not {p!r}")
        object.__setattr__(self, "passes", int(p))  # a numpy integer becomes a plain one
        m = self.max_side
        if m is not None:
            lo, hi = MAX_SIDES
            if isinstance(m, bool) or not isinstance(m, numbers.Integral) or not lo <= m <= hi:
                raise InputError(f"max_side must be None or an integer from {lo} to {hi}, not {m!r}")
            object.__setattr__(self, "max_side", int(m))

    def with_(self, **changes) -> "Pipeline":
        """A copy with some steps changed; a value of None keeps this pipeline's."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def as_dict(self) -> dict:
        """``{"init", "passes", "refine", "confidence", "max_side"}``."""
        return asdict(self)

    def describe(self) -> str:
        """What decides the answer, for tables: e.g. ``1 pass``, ``2 passes + ecc``,
        ``features start + 1 pass``. (The confidence is left out: it does not change the answer.)"""
        parts = [] if self.init == "identity" else [f"{self.init} start"]
        parts.append("1 pass" if self.passes == 1 else f"{self.passes} passes")
        if self.refine != "none":
            parts.append(self.refine)
        return " + ".join(parts)


#: The best answer by default. A second pass sees the source already close to the target, well
#: inside the training range, and is dropped where it does not help; the full-resolution refinement
#: then takes it to the images' own pixels, with moving objects as outliers, guarded the same way
#: (docs/passes.md, `ihn compare --protocol fullres`); the fast confidence costs little and says
#: when not to trust the answer.
DEFAULT = Pipeline()
#: The network alone: one pass, nothing before or after it.
NETWORK = Pipeline(init="identity", passes=1, refine="none", confidence="none")
