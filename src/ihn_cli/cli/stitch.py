"""``ihn stitch``: a planar mosaic from overlapping images, in any order."""

from __future__ import annotations

import click

from ._options import check_image_output, echo_json, engine_option, load_aligner, model_options, threads_option

__all__ = ["status_line", "stitch"]


def status_line(enabled: bool):
    """A callback that shows one status line on stderr (rewritten in place), or None when stderr
    is not a terminal (a log file or a pipe gets no progress)."""
    import sys

    if not enabled or not sys.stderr.isatty():
        return None

    def say(msg: str) -> None:
        sys.stderr.write("\r\033[K" + msg)
        sys.stderr.flush()

    return say


@click.command()
@click.argument("inputs", nargs=-1, required=True, metavar="IMAGES...|DIR")
@click.option("-o", "--output", required=True, metavar="FILE", help="The mosaic (.png, .jpg, .tif, .webp, .bmp).")
@model_options
@click.option("--reference-image", "reference", default=None, metavar="N|PATH",
              help="The image whose pixels the mosaic keeps (up to a translation): its index among the "
              "inputs or its path. Default: the best connected image.")
@click.option("--blend", type=click.Choice(["multiband", "feather", "none"]), default="multiband", show_default=True,
              help="How overlapping images are merged along their seams.")
@click.option("--no-exposure", is_flag=True, help="Skip the gain compensation between images.")
@click.option("--work-side", type=click.IntRange(256, 8192), default=2048, show_default=True, metavar="PX",
              help="Pairs are aligned on copies of at most this long side (the mosaic is warped at full size).")
@click.option("--min-confidence", type=click.FloatRange(0.0, 1.0), default=0.2, show_default=True, metavar="S",
              help="A pair whose alignment scores below S is not used.")
@click.option("--max-disagreement", type=click.FloatRange(0.1, 1000.0), default=3.0, show_default=True, metavar="PX",
              help="A pair that disagrees with the others by more than PX (after the global adjustment) "
              "is dropped where the images stay connected without it.")
@engine_option
@threads_option
@click.option("--quiet", "-q", is_flag=True, help="No progress line on stderr.")
def stitch(inputs, output, model, weights, reference, blend, no_exposure, work_side, min_confidence,
           max_disagreement, engine, threads, quiet):
    """Stitch overlapping images of a planar scene into one mosaic (documents, whiteboards, murals,
    slides, the ground seen from above).

    The images may come in any order: which ones overlap is found from SIFT features of reduced
    copies; each overlapping pair is aligned with `ihn align`'s pipeline (a feature start, the
    network, the full-resolution refinement); one global adjustment then places every image in the
    reference image's frame, dropping a pair that the others contradict; gain compensation,
    graph-cut seams and multi-band blending (OpenCV's detail module) make the pixels. Images that
    overlap none of the others are left out and reported.

    One JSON object on stdout: mosaic_size, for each image its path, mosaic_H_image (its pixels
    to the mosaic's), status and confidence, and the pairs used and dropped.

    \b
      ihn stitch scans/ -o page.png
      ihn stitch a.jpg b.jpg c.jpg -o mosaic.jpg --reference-image b.jpg
    """
    import os

    from .. import stitch as S
    from ..data import list_images
    from ..errors import InputError
    from ..imageio import write_image

    if len(inputs) == 1 and os.path.isdir(inputs[0]):
        paths = list_images(inputs[0])
        if not paths:
            raise InputError(f"no images in folder '{inputs[0]}'")
    else:
        paths = list(inputs)
    if len(paths) < 2:
        raise InputError(f"a mosaic needs at least two images, got {len(paths)}")
    for p in paths:  # a missing or unreadable image fails before any work
        if not os.path.isfile(p):
            raise InputError(f"image not found: '{p}'")
    check_image_output(output, paths)
    ref = _reference(reference, paths)
    aligner = load_aligner(model, weights, "auto", "auto", None, engine=engine, many=True, threads=threads)
    say = status_line(not quiet)
    try:
        m = S.plan(aligner, paths, reference=ref, work_side=work_side, min_confidence=min_confidence,
                   max_disagreement_px=max_disagreement, progress=say)
        if say:
            say("compositing")
        pixels = S.render(m, blend=blend, compensate=not no_exposure, progress=say)
        write_image(output, pixels)
    finally:
        if say:
            say("")
    echo_json({"mosaic": output, **m.to_dict(), "model": aligner.name, "engine": aligner.engine.name})


def _reference(reference: str | None, paths: list[str]) -> int | None:
    if reference is None:
        return None
    from ._options import same_file

    if reference.isdigit():
        k = int(reference)
        if k >= len(paths):
            raise click.UsageError(f"--reference-image {k}: there are {len(paths)} images (0..{len(paths) - 1})")
        return k
    for k, p in enumerate(paths):
        if same_file(p, reference):
            return k
    raise click.UsageError(f"--reference-image '{reference}' is none of the input images")
