"""What ``ihn align`` does with an answer, for one pair and in a batch: the confidence check and
the images written."""

from __future__ import annotations

from ..errors import LowConfidenceError

__all__ = ["check_confidence", "write_outputs", "status_warning", "status_summary"]


def check_confidence(result, min_confidence) -> None:
    """LowConfidenceError when the result's score is below ``min_confidence`` (None = no minimum)."""
    if min_confidence is None or result.confidence is None:
        return
    score = result.confidence.score
    if score < min_confidence:
        raise LowConfidenceError(f"confidence {score:.3f} is below --min-confidence {min_confidence:g}",
                                 hint="no output written")


def write_outputs(result, src_img, tgt_img, *, warped=None, overlay=None, mask=None,
                  overlay_style="falsecolor") -> dict:
    """Write the requested images; ``{"warped": path|None, "overlay": ..., "mask": ...}``.

    ``src_img`` (the source at its own size) is needed for ``warped`` and ``overlay``, ``tgt_img``
    for ``overlay`` only; the output sizes come from ``result`` (TGT's size for the warped image,
    SRC's for the mask). ``overlay_style`` is one of :data:`ihn_cli.render.OVERLAY_STYLES`.
    """
    from ..imageio import write_image
    from ..render import render_mask, render_overlay, warp_image

    if warped is not None:
        write_image(warped, warp_image(src_img, result.tgt_H_src, tuple(result.tgt_wh)))
    if overlay is not None:
        write_image(overlay, render_overlay(src_img, tgt_img, result.tgt_H_src, style=overlay_style))
    if mask is not None:
        write_image(mask, render_mask(result.mask, tuple(result.src_wh)))
    return {"warped": warped, "overlay": overlay, "mask": mask}


def status_warning(record: dict) -> str | None:
    """The warning line for one record whose ``status`` is not ``ok`` (None where it is, or has none)."""
    from ..confidence import OK_SCORE

    st = record.get("status")
    if st in (None, "ok"):
        return None
    score = record["confidence"]["score"]
    if st == "failed":
        return (f"Warning: the answer has likely failed (confidence {score:.3f}): "
                "the images may not show the same scene, or overlap too little")
    return f"Warning: doubtful answer (confidence {score:.3f}, ok from {OK_SCORE:g}); --min-confidence rejects such answers"


def status_summary(counts: dict, total: int, what: str) -> str | None:
    """One warning line for a batch or sequence: how many of ``total`` answers were doubtful or
    failed (``counts``: status -> number), None when all were ok."""
    parts = [f"{counts[k]} {k}" for k in ("doubtful", "failed") if counts.get(k)]
    if not parts:
        return None
    return f"Warning: {' and '.join(parts)} {what} of {total} (see their \"status\")"
