"""``ihn compare-mosaic`` and ``ihn compare-shake``: benchmarks of the many-image commands with truth
by construction (tile sets cut from photos; shaky sequences filmed over photos)."""

from __future__ import annotations

import click

from ._options import echo_json, load_aligner, model_options
from .stitch import status_line

__all__ = ["compare_mosaic", "compare_shake"]


def _photos(data: str) -> list[str]:
    from ..data import list_images
    from ..errors import InputError

    photos = list_images(data)
    if not photos:
        raise InputError(f"no images in folder '{data}'")
    return photos


def _fmt(v, spec=".3f"):
    return "-" if v is None else format(v, spec)


@click.command("compare-mosaic")
@click.argument("data", type=click.Path(file_okay=False), metavar="DIR")
@click.option("--sets", "n_sets", type=click.IntRange(1, 1000), default=20, show_default=True, metavar="N",
              help="Tile sets (cycling through the photos of DIR that are at least 900 px long).")
@click.option("--seed", type=int, default=0, show_default=True, metavar="S")
@model_options
@click.option("--json", "as_json", is_flag=True, help="Also print the figures as one JSON object on stdout.")
def compare_mosaic(data, n_sets, seed, model, weights, as_json):
    """Mosaic accuracy: `ihn stitch` against OpenCV's Stitcher (SCANS, PANORAMA) on tile sets.

    Each set: 4 to 12 tiles on a grid over a photo at its own size, overlapping by 20-50 %, each
    tile under its own homography (corners moved up to 6 %), with its own gain, gamma, blur and
    JPEG, shuffled. Error: every tile's corners in the method's mosaic, after one best-fit
    homography of the mosaic onto the photo, against their true places (mean, photo pixels).
    """
    from rich.console import Console

    from ..evaluate.mosaic_bench import run_mosaic_bench

    aligner = load_aligner(model, weights, "auto", "auto", None, many=True)
    say = status_line(True)
    out = run_mosaic_bench(aligner, _photos(data), n_sets, seed, progress=say)
    if say:
        say("")
    console = Console(stderr=True)
    console.print(f"{len(out['sets'])} tile sets from {data}, seed {seed}")
    for r in out["sets"]:
        cells = "  ".join(f"{m} {_fmt(r[m]['mean_px'], '.2f')} px ({r[m]['seconds']:.0f} s)"
                          for m in ("ihn", "opencv-scans", "opencv-panorama"))
        console.print(f"  {r['set']:<44} {r['tiles']:>2} tiles, overlap {r['overlap']:.2f}: {cells}")
    for m, s in out["methods"].items():
        console.print(f"{m:<16} completed {s['completed']}/{s['sets']}  mean corner error {_fmt(s['mean_px'])} px  "
                      f"(on the {out['sets_all_complete']} sets all complete: {_fmt(s['mean_px_on_sets_all_complete'])} px)"
                      f"  {s['seconds_per_set']:.1f} s per set")
    if as_json:
        echo_json({"data": data, "model": aligner.name, **out})


@click.command("compare-shake")
@click.argument("data", type=click.Path(file_okay=False), metavar="DIR")
@click.option("--sequences", "n_seq", type=click.IntRange(1, 1000), default=4, show_default=True, metavar="N")
@click.option("--frames", type=click.IntRange(8, 100_000), default=60, show_default=True, metavar="T")
@click.option("--smooth", "smooth_s", type=click.FloatRange(0.0, 60.0), default=1.0, show_default=True,
              metavar="SECONDS", help="ihn's Gaussian sigma (the sequences run at 30 fps).")
@click.option("--radius", type=click.IntRange(1, 1000), default=15, show_default=True, metavar="FRAMES",
              help="The vidstab-style baseline's moving-average radius.")
@click.option("--seed", type=int, default=0, show_default=True, metavar="S")
@model_options
@click.option("--json", "as_json", is_flag=True, help="Also print the figures as one JSON object on stdout.")
def compare_shake(data, n_seq, frames, smooth_s, radius, seed, model, weights, as_json):
    """Stabilisation: `ihn stabilize` against a vidstab-style baseline on shaky synthetic sequences.

    Each sequence: 640x360 frames at 30 fps filmed over a photo along a smooth path (pan, turn,
    zoom) with hand-shake (4 px, 0.4 degrees per frame), 1-2 walking objects, JPEG 90. Residual
    jitter: the output's crop corners in the smooth truth's frame, each frame against the mean of
    its neighbours (RMS, px); crop kept: the share of the frame's area, both methods cropped to the
    largest rectangle valid in every frame.
    """
    from rich.console import Console

    from ..evaluate.stabilize_bench import run_shake_bench

    aligner = load_aligner(model, weights, "auto", "auto", None, many=True)
    say = status_line(True)
    out = run_shake_bench(aligner, _photos(data), n_seq, seed, frames=frames, smooth_s=smooth_s, radius=radius,
                          progress=say)
    if say:
        say("")
    console = Console(stderr=True)
    console.print(f"{n_seq} shaky sequences of {frames} frames from {data}, seed {seed}")
    for m, s in out["methods"].items():
        console.print(f"{m:<14} residual jitter {s['jitter_px']:.3f} px   crop kept {100 * s['crop_kept']:.1f} %")
    if as_json:
        echo_json({"data": data, "model": aligner.name, **out})
