"""``ihn stabilize``: a steady video from a shaky one."""

from __future__ import annotations

import click

from ._options import echo_json, engine_option, load_aligner, model_options, threads_option

__all__ = ["stabilize"]


def _crop(value: str):
    if value in ("auto", "none"):
        return value
    try:
        r = float(value)
    except ValueError:
        raise click.BadParameter("auto, none or a ratio in (0, 1], e.g. 0.8") from None
    if not 0 < r <= 1:
        raise click.BadParameter("a ratio must be in (0, 1], e.g. 0.8")
    return r


@click.command()
@click.argument("source", metavar="VIDEO|DIR")
@click.option("-o", "--output", required=True, metavar="FILE", help="The stabilised video (.mp4, .avi, .mkv, .mov).")
@click.option("--method", type=click.Choice(["gaussian", "l1"]), default="gaussian", show_default=True,
              help="gaussian: the camera path smoothed by a Gaussian of --smooth seconds; l1: the L1-optimal "
              "path (Grundmann et al. 2011: still, constant-velocity and smoothly turning segments), a linear "
              "program (needs scipy: pip install 'ihn-cli[stabilize]').")
@click.option("--smooth", "smooth_s", type=click.FloatRange(0.0, 60.0), default=1.0, show_default=True,
              metavar="SECONDS", help="With --method gaussian: the Gaussian's sigma, seconds.")
@click.option("--crop", "crop", default="auto", show_default=True, metavar="auto|none|RATIO",
              help="auto: the largest rectangle of the frame's aspect valid in every frame; none: the whole "
              "frame (black where a frame does not reach); RATIO: a centred crop of that share of each side, "
              "the corrections kept within it.")
@click.option("--fps", type=click.FloatRange(0.1, 1000.0), default=None, metavar="F",
              help="Frame rate for a folder of frames (default 30; a video's own otherwise).")
@click.option("--work-side", type=click.IntRange(128, 4096), default=640, show_default=True, metavar="PX",
              help="Frames are aligned on copies of at most this long side (warped at full size).")
@model_options
@engine_option
@threads_option
@click.option("--quiet", "-q", is_flag=True, help="No progress line on stderr.")
def stabilize(source, output, method, smooth_s, crop, fps, work_side, model, weights, engine, threads, quiet):
    """Stabilise a video (or a folder of frames): the camera path from frame-to-frame homographies,
    smoothed, each frame warped by the correction and cropped to what stays valid in every frame,
    written at the input's frame rate.

    Two passes over the video (the path, then the frames), so memory does not grow with its length.
    One JSON object on stdout: the crop, the path before and after (per frame x, y of the frame's
    centre in the first frame's pixels, turn in degrees, scale), links that failed.

    \b
      ihn stabilize walk.mp4 -o steady.mp4
      ihn stabilize walk.mp4 -o steady.mp4 --method l1 --crop 0.8
    """
    from ..stabilize import stabilize as run
    from ..stabilize.video import check_video_output
    from .stitch import status_line

    crop = _crop(crop)
    check_video_output(output)
    if method == "l1":
        from ..stabilize.smooth import _linprog

        _linprog()  # a missing scipy fails before any work
    aligner = load_aligner(model, weights, "auto", "auto", None, engine=engine, many=True, threads=threads)
    say = status_line(not quiet)
    try:
        record = run(aligner, source, output, method=method, smooth_s=smooth_s, crop=crop, max_side=work_side,
                     fps=fps, progress=say)
    finally:
        if say:
            say("")
    echo_json({**record, "model": aligner.name, "engine": aligner.engine.name})
