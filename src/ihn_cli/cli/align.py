"""``ihn align``: estimate the homography between two images (or a batch of pairs)."""

from __future__ import annotations

import click

from ..errors import IHNError, ModelError
from ..pipeline import DEFAULT_MAX_SIDE
from ._command import Command
from ._options import aligner_options, check_outputs, echo_json, estimate_options, load_aligner, threads_option

__all__ = ["align"]

# One line of a batch file (cli/_batch.BATCH_LINE, not imported here: --help stays cheap).
_BATCH_LINE = "SOURCE<TAB>TARGET[<TAB>OUTPUT]"


@click.command(cls=Command, sections={
    "Many pairs": ("batch", "batch_size", "dask_address", "sequence", "reference", "stabilized", "every", "anchor"),
    "Advanced": ("iters", "scales", "device", "precision", "engine", "threads", "init", "passes", "max_side"),
})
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
    metavar="B",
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
@click.option("--max-side", type=click.IntRange(128, 4096), default=DEFAULT_MAX_SIDE, show_default=True, metavar="PX",
              help="Align images larger than this on copies of this long side (the answer is in the full images' "
              "pixels): smaller is faster, larger keeps finer detail.")
@threads_option
@click.option("--dask", "dask_address", metavar="ADDRESS", default=None,
              help="With --batch: align the chunks on a Dask cluster (its scheduler's address, e.g. "
              "tcp://host:8786, or 'local' for one worker per core here, each on --threads threads, default 1); the same "
              "records, in order.")
def align(src, tgt, warped, overlay, overlay_style, mask, model, weights, iters, scales, device, precision, engine, init,
          passes, refine, confidence, min_confidence, fmt, batch, batch_size, sequence, reference, stabilized, every,
          anchor, max_side, threads, dask_address):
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
    "H_to_previous" and "anchor" (reference, keyframe or chain; see docs/cli.md), and the speed is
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
    estimate = {"init": init, "passes": passes, "refine": refine, "confidence": confidence,
                "max_side": max_side}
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
                        device, precision, engine, estimate, threads)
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
                     min_confidence, threads, dask_address)
        return
    if dask_address is not None:
        raise click.UsageError("--dask needs --batch FILE")

    if src is None or tgt is None:
        raise click.UsageError("give SRC and TGT (or --batch FILE)")
    if src == "-" and tgt == "-":
        raise click.UsageError("SRC and TGT cannot both be '-' (stdin)")
    # Bad output paths fail before any work is done.
    check_outputs({"-o": warped, "--overlay": overlay, "--mask": mask}, inputs=(src, tgt))
    from ..pair import load_image
    from ..result import pair_record
    from ..runtime import gc_paused, on_thread
    from ._outputs import check_confidence, status_warning, write_outputs

    with gc_paused():  # the start-up: imports, reading, the model (runtime.gc_paused)
        # The images are decoded (C code, without the GIL) while the engine loads; an image's
        # error is still the one reported when both fail, as if they were read first.
        side = estimate["max_side"]
        reading = on_thread(lambda: (
            load_image(src, side, keep_full=warped is not None or overlay is not None, what="source"),
            load_image(tgt, side, keep_full=overlay is not None, what="target")))
        try:
            aligner = load_aligner(model, weights, device, precision, iters, engine, threads=threads)
        except BaseException:
            reading()
            raise
        src_img, tgt_img = reading()
    if mask is not None and not aligner.config.get("mov"):
        raise ModelError(
            f"--mask needs a model with an inlier mask; '{aligner.name}' has none",
            hint="use a -mov model, e.g. --model ihn-mov-2s",
        )
    result = aligner.align(src_img, tgt_img, iters=iters, scales=scales, **estimate)
    check_confidence(result, min_confidence)
    outputs = write_outputs(result, src_img.full, tgt_img.full, warped=warped, overlay=overlay, mask=mask,
                            overlay_style=overlay_style or "falsecolor")
    record = pair_record(src, tgt, result, outputs)
    if fmt == "json":
        echo_json(record)
    else:
        click.echo(_text_summary(record))
    warning = status_warning(record)
    if warning is not None:
        click.echo(warning, err=True)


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
    start = r["refine_start"]
    lines.append(f"refine      {r['refine_status']}" + (" (refined)" if r["refined"] else "")
                 + ("" if start in (None, "given") else f", from the {start} start"))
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
                 min_confidence, threads=None, dask_address=None) -> None:
    """Run ``ihn align --batch`` (see ``_batch``, and ``_dask`` with ``--dask``): one NDJSON line
    per pair, exit 1 if any failed."""
    from ._outputs import status_summary

    if batch != "-":
        _batch_file_readable(batch)  # a bad path fails before the model is loaded
    align_kw = {"iters": iters, "scales": scales, **estimate}
    if dask_address is not None:
        from ._dask import run_batch_dask

        spec = {"model": model, "weights": weights, "device": device, "precision": precision, "iters": iters,
                "engine": engine, "threads": threads or (1 if dask_address == "local" else None)}
        total, failed, statuses = run_batch_dask(batch, dask_address, spec, batch_size, align_kw, min_confidence)
    else:
        from ._batch import run_batch

        aligner = load_aligner(model, weights, device, precision, iters, engine, many=True, threads=threads)
        total, failed, statuses = run_batch(batch, aligner, batch_size, align_kw, min_confidence)
    warning = status_summary(statuses, total - failed, "answers")
    if warning is not None:
        click.echo(warning, err=True)
    if failed:
        raise IHNError(f"{failed} of {total} pairs failed (see their \"error\" fields)")


def _batch_file_readable(batch: str) -> None:
    from ._batch import open_batch

    open_batch(batch).close()


# ----------------------------------------------------------------------------------------------
# sequence


def _align_sequence(path, reference, stabilized, every, anchor, batch_size, model, weights, iters, scales, device,
                    precision, engine, estimate, threads=None) -> None:
    """Run ``ihn align --sequence``: one NDJSON line per processed frame, the speed on stderr."""
    import time

    from ..sequence import check_sequence, prepare_output_dir, run_sequence

    check_sequence(path)  # bad paths fail before the model is loaded
    if stabilized is not None:
        prepare_output_dir(stabilized)
    from ._progress import progress

    aligner = load_aligner(model, weights, device, precision, iters, engine, many=True)
    from ._outputs import status_summary

    t0 = time.perf_counter()
    frames = failed = 0
    statuses = {}
    with progress("aligned", "frames") as shown:
        for rec in run_sequence(aligner, path, reference=reference, every=every, stabilized=stabilized,
                                batch_size=batch_size, anchor=anchor, iters=iters, scales=scales, **estimate):
            echo_json(rec)
            frames += 1
            failed += "error" in rec
            statuses[rec.get("status")] = statuses.get(rec.get("status"), 0) + 1
            shown.advance()
    seconds = time.perf_counter() - t0
    fps = frames / seconds if seconds > 0 else float("inf")
    click.echo(f"{frames} frames in {seconds:.2f} s ({fps:.2f} fps)", err=True)
    warning = status_summary(statuses, frames - 1, "frame links")
    if warning is not None:
        click.echo(warning, err=True)
    if failed:
        raise IHNError(f"{failed} of {frames - 1} frame links failed (see their \"error\" fields; taken as identity)")
