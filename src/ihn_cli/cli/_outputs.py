"""What ``ihn align`` does with an answer, for one pair and in a batch: the confidence check and
the images written."""

from __future__ import annotations

from ..errors import LowConfidenceError

__all__ = ["check_confidence", "write_outputs"]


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
