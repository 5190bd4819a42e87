"""``ihn align``: estimate the homography between two images (or a batch of pairs)."""

from __future__ import annotations

import click

from ..errors import IHNError, LowConfidenceError, ModelError
from ._options import aligner_options, check_outputs, echo_json, estimate_options, load_aligner

__all__ = ["align", "result_record", "full_frame_result"]

# One line of a batch file (cli/_batch.BATCH_LINE, not imported here: --help stays cheap).
_BATCH_LINE = "SOURCE<TAB>TARGET[<TAB>OUTPUT]"
#: --max-side's default: larger images are aligned on copies of this long side. Up to it the
#: full-resolution stage gains from native detail; beyond it, on soft pixels, fewer cells have
#: the texture it needs (README, Large images).
DEFAULT_MAX_SIDE = 2048


@click.command()
@click.argument("src", required=False, metavar="SRC")
@click.argument("tgt", required=False, metavar="TGT")
@click.option("-o", "--output", "warped", metavar="FILE", help="Write SRC warped into TGT's frame, at TGT's size.")
@click.option("--overlay", metavar="FILE", help="Write a picture of the alignment: the warped SRC with TGT.")
@click.option("--overlay-style", type=click.Choice(["falsecolor", "checker", "blend"]), default=None,
              help="falsecolor (default): gray where SRC and TGT agree, green / magenta where they differ; "
                   "checker: alternate tiles of TGT and the warped SRC; blend: half of each.")
@click.option("--mask", metavar="FILE", help="Write the inlier mask, in SRC's frame (-mov models only).")
@aligner_options
@estimate_options
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["json", "text"]),
    default="json",
    show_default=True,
    help="json: one JSON object on stdout; text: a summary for people.",
)
@click.option(
    "--batch",
    metavar="FILE",
    default=None,
    help=f"Align many pairs: each line {_BATCH_LINE} ('-' = stdin); NDJSON on stdout.",
)
@click.option(
    "--batch-size",
    type=click.IntRange(1, 1024),
    default=16,
    show_default=True,
    help="Pairs sent through the network at once with --batch (and --sequence).",
)
@click.option(
    "--sequence",
    metavar="DIR|VIDEO",
    default=None,
    help="Align a sequence (a folder of images sorted by name, or a video) frame to frame and to a "
    "reference frame; NDJSON on stdout, one line per frame.",
)
@click.option(
    "--reference",
    type=click.Choice(["first", "middle"]),
    default="first",
    show_default=True,
    help="With --sequence: the frame the others are aligned to.",
)
@click.option("--stabilized", metavar="DIR", default=None,
              help="With --sequence: write every frame warped into the reference frame, as DIR/NNNNNN.png.")
@click.option("--every", type=click.IntRange(1), default=1, show_default=True, metavar="N",
              help="With --sequence: use every N-th frame only.")
@click.option("--anchor", type=click.Choice(["keyframes", "chain"]), default="keyframes", show_default=True,
              help="With --sequence: keyframes = refine each frame against the reference (or the latest key "
              "frame) where they overlap, so that errors do not add up; chain = the product of the links only.")
@click.option("--max-side", type=click.IntRange(128, 4096), default=None, metavar="PX",
              help=f"Align images larger than this on copies of this long side (default {DEFAULT_MAX_SIDE}; the "
              "answer is in the full images' pixels): smaller is faster, larger keeps finer detail.")
def align(src, tgt, warped, overlay, overlay_style, mask, model, weights, iters, scales, device, precision, engine, init,
          passes, refine, confidence, min_confidence, fmt, batch, batch_size, sequence, reference, stabilized, every,
          anchor, max_side):
    """Estimate the homography H that maps SRC's pixels onto TGT's (tgt_H_src).

    Prints one JSON object on stdout: the sizes, the homography and its inverse (3x3,
    row-major, H[2][2] = 1), where SRC's corners (TL, TR, BR, BL) land in TGT, and the
    outputs written. Pixel centres are at integer coordinates. SRC or TGT may be '-'
    (an image on stdin), not both.

    With --batch FILE, each line of FILE is SOURCE<TAB>TARGET[<TAB>OUTPUT] (blank lines and
    '#' comments skipped). The model is loaded once; stdout gets one JSON line per pair, in
    order, with its 1-based "line"; a pair that fails gets an "error" field instead and the
    batch goes on. The exit status is 1 if any pair failed.

    Every answer carries a "confidence" (unless --confidence none); with --min-confidence S a
    pair whose score is below S fails with exit code 9 before any image is written (in a
    batch: that pair's "error").

    With --sequence DIR|VIDEO, consecutive frames are aligned and chained to the reference
    frame, and each frame is refined directly against the reference (or the latest key frame)
    where they overlap enough (--anchor keyframes); each frame's line has "H_to_reference",
    "H_to_previous" and "anchor" (reference, keyframe or chain; see the README), and the speed is
    reported on stderr at the end.

    \b
      ihn align a.jpg b.jpg -o a_in_b.png
      ihn align a.jpg b.jpg | ihn warp a.jpg --matrix - -o a_in_b.png
      ihn align --batch pairs.tsv > results.ndjson
      ihn align --sequence frames/ --stabilized stable/ > track.ndjson
    """
    if overlay_style is not None and overlay is None:
        raise click.UsageError("--overlay-style needs --overlay FILE")
    if min_confidence is not None and confidence == "none":
        raise click.UsageError("--min-confidence needs a confidence: use --confidence fast or full")
    estimate = {"init": init, "passes": passes, "refine": refine, "confidence": confidence}
    if sequence is not None:
        if src is not None or tgt is not None or batch is not None:
            raise click.UsageError("give either SRC TGT, --batch FILE or --sequence DIR|VIDEO")
        for opt, value in (("-o", warped), ("--overlay", overlay), ("--mask", mask),
                           ("--min-confidence", min_confidence)):
            if value is not None:
                raise click.UsageError(f"{opt} cannot be used with --sequence")
        if fmt != "json":
            raise click.UsageError("--sequence writes NDJSON; --format text is not available with it")
        _align_sequence(sequence, reference, stabilized, every, anchor, batch_size, model, weights, iters, scales,
                        device, precision, engine, estimate, max_side or DEFAULT_MAX_SIDE)
        return
    for opt, value, default in (("--reference", reference, "first"), ("--stabilized", stabilized, None),
                                ("--every", every, 1), ("--anchor", anchor, "keyframes")):
        if value != default:
            raise click.UsageError(f"{opt} needs --sequence")

    if batch is not None:
        if src is not None or tgt is not None:
            raise click.UsageError("give either SRC TGT or --batch FILE, not both")
        for opt, value in (("-o", warped), ("--overlay", overlay), ("--mask", mask)):
            if value is not None:
                raise click.UsageError(f"{opt} cannot be used with --batch (the OUTPUT column says where to write)")
        if fmt != "json":
            raise click.UsageError("--batch writes NDJSON; --format text is not available with it")
        _align_batch(batch, batch_size, model, weights, iters, scales, device, precision, engine, estimate,
                     min_confidence, max_side or DEFAULT_MAX_SIDE)
        return

    if src is None or tgt is None:
        raise click.UsageError("give SRC and TGT (or --batch FILE)")
    if src == "-" and tgt == "-":
        raise click.UsageError("SRC and TGT cannot both be '-' (stdin)")
    # Bad output paths fail before any work is done.
    check_outputs({"-o": warped, "--overlay": overlay, "--mask": mask}, inputs=(src, tgt))
    from ..runtime import gc_paused, on_thread

    with gc_paused():  # the start-up: imports, reading, the model (runtime.gc_paused)
        from ..imageio import image_size

        # The images are decoded (C code, without the GIL) while the engine loads; an image's
        # error is still the one reported when both fail, as if they were read first.
        side = max_side or DEFAULT_MAX_SIDE
        reading = on_thread(lambda: (_read_for_work(src, side, full=warped is not None or overlay is not None),
                                     _read_for_work(tgt, side, full=overlay is not None)))
        try:
            aligner = load_aligner(model, weights, device, precision, iters, engine)
        except BaseException:
            reading()
            raise
        (src_img, src_work, src_wh), (tgt_img, tgt_work, tgt_wh) = reading()
    if mask is not None and not aligner.config.get("mov"):
        raise ModelError(
            f"--mask needs a model with an inlier mask; '{aligner.name}' has none",
            hint="use a -mov model, e.g. --model ihn-mov-2s",
        )
    result = aligner.align(src_work, tgt_work, iters=iters, scales=scales, **estimate)
    del src_work, tgt_work
    result = full_frame_result(result, image_size(src_img), image_size(tgt_img), src_wh, tgt_wh)
    _check_confidence(result, min_confidence)
    outputs = _write_outputs(result, src_img, tgt_img, warped=warped, overlay=overlay, mask=mask,
                             overlay_style=overlay_style or "falsecolor")
    record = result_record(src, tgt, result, outputs)
    if fmt == "json":
        echo_json(record)
    else:
        click.echo(_text_summary(record))


def _read_for_work(path: str, side: int, full: bool):
    """``(image, working_copy, full_wh)``: ``image`` at full size when ``full`` (an output needs it),
    else the working copy itself; the working copy has its long side at most ``side`` (``--max-side``),
    read at that size where the format allows."""
    from ..imageio import image_size, read_image, read_image_reduced, reduce_image

    if not full:
        work, wh = read_image_reduced(path, side)
        return work, work, wh
    img = read_image(path)
    return img, reduce_image(img, side), image_size(img)


def full_frame_result(result, src_work_wh, tgt_work_wh, src_wh, tgt_wh):
    """``result`` of images aligned at working sizes, re-expressed for the full-size images:
    the homography between the full frames (``geometry.resize_H``), their sizes, the
    forward-backward error in full target pixels. The mask stays at the working size (it is
    resized when written). Returns ``result`` itself when nothing was reduced."""
    import dataclasses

    from .. import geometry as geo

    src_work_wh, tgt_work_wh = tuple(src_work_wh), tuple(tgt_work_wh)
    src_wh, tgt_wh = tuple(src_wh), tuple(tgt_wh)
    if (src_work_wh, tgt_work_wh) == (src_wh, tgt_wh):
        return result
    H = geo.normalize(geo.resize_H(result.tgt_H_src, src_work_wh, src_wh, tgt_work_wh, tgt_wh))
    conf = result.confidence
    if conf is not None and conf.fb_error_px is not None:
        conf = dataclasses.replace(conf, fb_error_px=conf.fb_error_px * max(tgt_wh) / max(tgt_work_wh))
    return dataclasses.replace(result, tgt_H_src=H, src_wh=src_wh, tgt_wh=tgt_wh, confidence=conf)


def result_record(source: str, target: str, result, outputs: dict) -> dict:
    """The JSON object ``ihn align`` prints for one pair (see the README's schema)."""
    d = result.to_dict()
    return {
        "source": source,
        "target": target,
        **{k: d[k] for k in ("source_size", "target_size", "homography", "inverse", "corners")},
        **{k: d[k] for k in ("model", "iters", "scales")},
        "elapsed_ms": round(d["elapsed_ms"], 3),
        "device": d["device"],
        "precision": d["precision"],
        "precision_reason": d["precision_reason"],
        "engine": d["engine"],
        **{k: d[k] for k in ("init", "passes", "refined", "refine_status", "refine_detail", "refine_stats",
                             "confidence")},
        "outputs": outputs,
    }


def _check_confidence(result, min_confidence) -> None:
    """LowConfidenceError when the result's score is below ``min_confidence`` (None = no minimum)."""
    if min_confidence is None or result.confidence is None:
        return
    score = result.confidence.score
    if score < min_confidence:
        raise LowConfidenceError(f"confidence {score:.3f} is below --min-confidence {min_confidence:g}",
                                 hint="no output written")


def _write_outputs(result, src_img, tgt_img, *, warped=None, overlay=None, mask=None,
                   overlay_style="falsecolor") -> dict:
    """Write the requested images; ``{"warped": path|None, "overlay": ..., "mask": ...}``.

    ``src_img`` is needed for ``warped`` and ``overlay``, ``tgt_img`` for ``overlay`` only; the
    output sizes come from ``result`` (TGT's size for the warped image, SRC's for the mask).
    ``overlay_style`` is one of :data:`ihn_cli.render.OVERLAY_STYLES`.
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


def _text_summary(r: dict) -> str:
    """A human summary of one record."""
    sw, sh = r["source_size"]
    tw, th = r["target_size"]
    lines = [
        f"source      {r['source']}  ({sw}x{sh})",
        f"target      {r['target']}  ({tw}x{th})",
        f"model       {r['model']}, {r['iters']} iterations, {r['scales']} scale(s), "
        f"{r['engine']} engine, {r['device']} {r['precision']}, {r['elapsed_ms']:.1f} ms",
    ]
    init = r["init"]
    if init["mode"] != "identity":
        motion = "-" if init["motion_px"] is None else f"{init['motion_px']:.1f} px"
        lines.append(f"init        {init['mode']}: used {init['used']} "
                     f"(feature inliers {init['inliers'] if init['inliers'] is not None else '-'}, motion {motion})")
    lines.append(f"refine      {r['refine_status']}" + (" (refined)" if r["refined"] else ""))
    c = r["confidence"]
    if c is not None:
        fb = "" if c["fb_error_px"] is None else f", forward-backward {c['fb_error_px']:.2f} px"
        lines.append(f"confidence  {c['score']:.3f} (ncc {c['ncc']:.3f}, high-pass {c['ncc_highpass']:.3f}, "
                     f"overlap {100 * c['overlap']:.0f} %{fb})")
    lines.append("homography  (maps a source pixel to a target pixel)")
    lines += ["  " + "  ".join(f"{v:12.6g}" for v in row) for row in r["homography"]]
    lines.append("corners     source corner -> target pixel")
    src_corners = [(0, 0), (sw - 1, 0), (sw - 1, sh - 1), (0, sh - 1)]
    for label, (cx, cy), (x, y) in zip(("TL", "TR", "BR", "BL"), src_corners, r["corners"]):
        lines.append(f"  {label} ({cx:4d}, {cy:4d}) -> ({x:9.2f}, {y:9.2f})")
    for kind, path in r["outputs"].items():
        if path is not None:
            lines.append(f"wrote {kind:<7s} {path}")
    # A file or model name holding a newline or another control character stays on its line.
    return "\n".join("".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in line) for line in lines)


# ----------------------------------------------------------------------------------------------
# batch


def _align_batch(batch, batch_size, model, weights, iters, scales, device, precision, engine, estimate,
                 min_confidence, max_side: int) -> None:
    """Run ``ihn align --batch`` (see ``_batch``): one NDJSON line per pair, exit 1 if any failed."""
    from ._batch import run_batch

    if batch != "-":
        _batch_file_readable(batch)  # a bad path fails before the model is loaded
    aligner = load_aligner(model, weights, device, precision, iters, engine, many=True)
    total, failed = run_batch(batch, aligner, batch_size, {"iters": iters, "scales": scales, **estimate},
                              min_confidence, _write_outputs, result_record, _check_confidence, max_side)
    if failed:
        raise IHNError(f"{failed} of {total} pairs failed (see their \"error\" fields)")


def _batch_file_readable(batch: str) -> None:
    from ._batch import open_batch

    open_batch(batch).close()


# ----------------------------------------------------------------------------------------------
# sequence


def _align_sequence(path, reference, stabilized, every, anchor, batch_size, model, weights, iters, scales, device,
                    precision, engine, estimate, max_side: int) -> None:
    """Run ``ihn align --sequence``: one NDJSON line per processed frame, the speed on stderr."""
    import time

    from ..sequence import check_sequence, prepare_output_dir, run_sequence

    check_sequence(path)  # bad paths fail before the model is loaded
    if stabilized is not None:
        prepare_output_dir(stabilized)
    aligner = load_aligner(model, weights, device, precision, iters, engine, many=True)
    t0 = time.perf_counter()
    frames = failed = 0
    for rec in run_sequence(aligner, path, reference=reference, every=every, stabilized=stabilized,
                            batch_size=batch_size, anchor=anchor, max_side=max_side, iters=iters, scales=scales,
                            **estimate):
        echo_json(rec)
        frames += 1
        failed += "error" in rec
    seconds = time.perf_counter() - t0
    fps = frames / seconds if seconds > 0 else float("inf")
    click.echo(f"{frames} frames in {seconds:.2f} s ({fps:.2f} fps)", err=True)
    if failed:
        raise IHNError(f"{failed} of {frames - 1} frame links failed (see their \"error\" fields; taken as identity)")
