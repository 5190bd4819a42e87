"""What an alignment returns: :class:`AlignResult`, one pair's answer, and its JSON form.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel that shows it; pixel centres at integer coordinates; sizes ``(w, h)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import confidence as conf
from . import geometry as geo
from . import refine as rf

__all__ = ["AlignResult", "init_info", "ANSWER_FIELDS", "answer_fields", "pair_record", "error_record"]


def init_info(mode: str) -> dict:
    """The ``init`` field of a result that ran no feature start (``mode`` as asked)."""
    return rf.choose_init(None, mode, (1, 1), (1, 1))[1]


@dataclass
class AlignResult:
    """One pair's answer.

    Attributes:
        tgt_H_src: ``(3, 3)`` float64, ``H[2, 2] = 1``; maps a source pixel to the target pixel.
        src_wh, tgt_wh: the images' sizes ``(w, h)``.
        model: the model's name; iters, scales: what the network ran.
        elapsed_ms: wall time of preprocessing + init + network + conversion + refinement +
            confidence for this pair (in a batch, the chunk's time shared evenly among its pairs;
            reading files not included).
        mask: ``(h, w)`` float32 inlier mask in [0, 1] at the source image's size (-mov models), else None.
        device, precision: where and how the network ran; precision_reason: why that precision
            (``auto`` resolves per device, see :mod:`ihn_cli.precision`).
        engine: what ran the network, ``torch`` or ``onnx`` (see :mod:`ihn_cli.engine`).
        init: ``{"mode", "used", "inliers", "motion_px"}``: the init asked for, the one used
            (``identity`` or ``features``), the feature estimate's RANSAC inliers and its corner
            motion in px of the 128 frame (None where the features were not run or found nothing).
        refined: whether the refinement was kept; refine_status: ``off`` (not asked), ``ok``,
            ``failed``, ``diverged`` or ``worse`` (see :class:`ihn_cli.refine.RefineResult` and
            :class:`ihn_cli.fullres.FullresResult`); refine_detail: one line on why.
        refine_start: the candidate the answer came from (``given``: the network's answer;
            ``features``, ``turn180+network``, ``given+ecc``, ...: see
            :func:`ihn_cli.fullres.refine_or_restart`); None without a refinement.
        refine_stats: with ``refine="fullres"``, the evidence of its last level
            (:meth:`ihn_cli.fullres.FullresResult.stats`: ``patches``, ``inliers``,
            ``inlier_fraction``, ``residual_px``), else None.
        confidence: a :class:`ihn_cli.confidence.Confidence`, or None (``confidence="none"``);
            ``status`` (a property) reads it: ``ok``, ``doubtful`` or ``failed``.
        passes: network passes kept (1 = the network once; see ``Aligner.align(passes=...)``).
    """

    tgt_H_src: np.ndarray
    src_wh: tuple[int, int]
    tgt_wh: tuple[int, int]
    model: str
    iters: int
    scales: int
    elapsed_ms: float
    mask: np.ndarray | None = field(default=None, repr=False)
    device: str = "cpu"
    precision: str = "fp32"
    precision_reason: str = "asked for"
    engine: str = "torch"
    init: dict = field(default_factory=lambda: init_info("identity"))
    refined: bool = False
    refine_status: str = "off"
    refine_detail: str = field(default="", repr=False)
    refine_start: str | None = None
    refine_stats: dict | None = field(default=None, repr=False)
    confidence: conf.Confidence | None = None
    passes: int = 1

    @property
    def status(self) -> str | None:
        """``ok``, ``doubtful`` or ``failed`` from the confidence score
        (:func:`ihn_cli.confidence.status`); None without a confidence."""
        return conf.status(None if self.confidence is None else self.confidence.score)

    @property
    def inverse(self) -> np.ndarray:
        """``src_H_tgt``, ``(3, 3)`` float64, normalised."""
        return geo.invert(self.tgt_H_src)

    @property
    def corners(self) -> np.ndarray:
        """``(4, 2)``: the source's TL, TR, BR, BL corner pixel centres, in target pixels."""
        w, h = self.src_wh
        return geo.project(self.tgt_H_src, geo.image_corners(h, w))

    def to_dict(self) -> dict:
        """JSON-able summary (no mask): homography, inverse, corners, sizes as ``[w, h]``, ..."""
        return {
            "homography": self.tgt_H_src.tolist(),
            "inverse": self.inverse.tolist(),
            "corners": self.corners.tolist(),
            "model": self.model,
            "iters": int(self.iters),
            "scales": int(self.scales),
            "elapsed_ms": float(self.elapsed_ms),
            "source_size": [int(self.src_wh[0]), int(self.src_wh[1])],
            "target_size": [int(self.tgt_wh[0]), int(self.tgt_wh[1])],
            "device": self.device,
            "precision": self.precision,
            "precision_reason": self.precision_reason,
            "engine": self.engine,
            "init": dict(self.init),
            "passes": int(self.passes),
            "refined": bool(self.refined),
            "refine_status": self.refine_status,
            "refine_start": self.refine_start,
            "refine_detail": self.refine_detail,
            "refine_stats": None if self.refine_stats is None else dict(self.refine_stats),
            "confidence": None if self.confidence is None else self.confidence.to_dict(),
            "status": self.status,
        }


#: The fields of an answer in a record, in their order (see docs/cli.md's schema).
ANSWER_FIELDS = ("source_size", "target_size", "homography", "inverse", "corners", "model", "iters", "scales",
                 "elapsed_ms", "device", "precision", "precision_reason", "engine", "init", "passes", "refined",
                 "refine_status", "refine_start", "refine_detail", "refine_stats", "confidence", "status")


def answer_fields(result: AlignResult, fields=ANSWER_FIELDS) -> dict:
    """``fields`` of ``result``'s JSON form, in that order (``elapsed_ms`` to the microsecond)."""
    d = result.to_dict()
    d["elapsed_ms"] = round(d["elapsed_ms"], 3)
    return {k: d[k] for k in fields}


def pair_record(source, target, result: AlignResult, outputs: dict, line: int | None = None) -> dict:
    """The JSON record of one aligned pair: ``ihn align``'s object, a ``--batch`` line (with its
    1-based ``line`` first)."""
    head = {} if line is None else {"line": line}
    return {**head, "source": source, "target": target, **answer_fields(result), "outputs": outputs}


def error_record(error, **context) -> dict:
    """The JSON record of an input that got no answer: ``context`` (e.g. ``line``, ``source``,
    ``target``) and ``error``, the one-line message."""
    return {**context, "error": str(error)}
