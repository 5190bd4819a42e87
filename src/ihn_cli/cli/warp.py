"""``ihn warp``: warp an image with a homography, e.g. the one ``ihn align`` printed."""

from __future__ import annotations

import click
import numpy as np

from ..errors import InputError
from ..textfiles import read_stdin_text, read_text
from ._options import check_image_output, threads_option

__all__ = ["warp"]

@click.command()
@click.argument("src", metavar="SRC")
@click.option(
    "--matrix",
    required=True,
    metavar="FILE|-",
    help="The homography: ihn align's JSON (or NDJSON: its first line), OpenCV FileStorage XML/YAML/JSON, "
    "or plain text (9 numbers, e.g. Oxford's H1to2p); '-' = stdin.",
)
@click.option("-o", "--output", required=True, metavar="FILE", help="Where to write the warped image.")
@click.option("--size", metavar="WxH", help="Output size (default: the JSON's target_size, else SRC's size).")
@click.option("--like", metavar="IMAGE", help="Output size = this image's size.")
@click.option("--inverse", is_flag=True, help="Warp with the inverse matrix (the target back into the source frame).")
@threads_option
def warp(src, matrix, output, size, like, inverse, threads):
    """Warp SRC with a homography H (tgt_H_src: a SRC pixel to an output pixel).

    The matrix file is any that `ihn compare --gt` reads: ihn align's JSON (its "homography",
    and "target_size" as the output size) or NDJSON, a bare 3x3 JSON list, an OpenCV
    FileStorage XML/YAML/JSON file (its 3x3 matrix; with several, the one named H), or plain
    text of 9 numbers, row-major (Oxford's H1to2p, HPatches' H_1_2). With --inverse the
    inverse is used and the default size is the JSON's "source_size". --size or --like
    override the size; without any size, SRC's own.

    \b
      ihn align a.jpg b.jpg | ihn warp a.jpg --matrix - -o a_in_b.png
      ihn warp b.jpg --matrix result.json --inverse -o b_in_a.png
      ihn warp img1.ppm --matrix H1to2p --like img2.ppm -o img1_in_2.png
    """
    del threads  # OpenCV's, set by the option itself: the warp is OpenCV's
    if size is not None and like is not None:
        raise click.UsageError("--size and --like are mutually exclusive")
    if src == "-" and matrix == "-":
        raise click.UsageError("SRC and --matrix cannot both be '-' (stdin)")
    check_image_output(output, inputs=(src, like))
    out_wh = _parse_size(size) if size is not None else None

    from pathlib import Path

    from ..homography_files import parse_matrix
    from ..imageio import image_size, read_image, write_image
    from ..render import warp_image

    H, sizes = parse_matrix(_read_text(matrix), "<stdin>" if matrix == "-" else matrix,
                            suffix="" if matrix == "-" else Path(matrix).suffix)
    if inverse:
        H = np.linalg.inv(H)  # the warp does not depend on H's scale: no need to normalise
    src_img = read_image(src)
    if out_wh is None and like is not None:
        out_wh = image_size(read_image(like))
    if out_wh is None:
        out_wh = sizes.get("source_size" if inverse else "target_size") or image_size(src_img)
    write_image(output, warp_image(src_img, H, tuple(out_wh)))


def _parse_size(text: str):
    from ..render import parse_size

    try:
        return parse_size(text)
    except InputError as e:  # a bad option value is a usage error (exit 2)
        raise click.BadParameter(e.message, param_hint="--size") from None


def _read_text(matrix: str) -> str:
    if matrix == "-":
        return read_stdin_text("matrix from standard input")
    return read_text(matrix, "matrix file", stdin_ok=True)
