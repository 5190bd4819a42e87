"""``ihn compare --protocol mosaic|shake``: the many-image benchmarks, with truth by construction
(tile sets cut from photos for ``ihn stitch``; shaky sequences filmed over photos for ``ihn stabilize``).

mosaic: each set is 4 to 12 tiles on a grid over a photo at its own size, overlapping by 20-50 %,
each tile under its own homography (corners moved up to 6 %), with its own gain, gamma, blur and
JPEG, shuffled (:mod:`ihn_cli.evaluate.mosaic_bench`). shake: 60 frames of 640x360 at 30 fps
filmed over a photo along a smooth path with hand-shake and walking objects
(:mod:`ihn_cli.evaluate.stabilize_bench`).
"""

from __future__ import annotations

import click

from ._options import echo_json, load_aligner

__all__ = ["DEFAULT_SEQUENCES", "DEFAULT_SETS", "SHAKE_FRAMES", "compare_many"]

#: --pairs' meaning and default with these protocols: tile sets (mosaic), sequences (shake).
DEFAULT_SETS = 20
DEFAULT_SEQUENCES = 4
SHAKE_FRAMES = 60


def _photos(data: str | None) -> list[str]:
    from ..data import list_images
    from ..errors import InputError

    if data is None:
        raise click.UsageError("give DIR, the photos the sets or sequences are made from")
    photos = list_images(data)
    if not photos:
        raise InputError(f"no images in folder '{data}'")
    return photos


def _fmt(v, spec=".3f"):
    return "-" if v is None else format(v, spec)


def compare_many(protocol: str, data, n, seed: int, methods: str | None, as_json: bool,
                 threads: int | None = None) -> None:
    """Run the ``mosaic`` or ``shake`` benchmark on ``n`` cases (None or --pairs' default: the
    protocol's own), the model ``methods`` names (one registered model; default ihn-1s)."""
    from rich.console import Console

    from .stitch import status_line

    ctx = click.get_current_context()
    if ctx.get_parameter_source("n_pairs") == click.core.ParameterSource.DEFAULT:
        n = DEFAULT_SETS if protocol == "mosaic" else DEFAULT_SEQUENCES
    if methods is not None and ("," in methods or "+" in methods or methods in ("sift", "orb", "magsac")):
        raise click.UsageError(f"--protocol {protocol} compares fixed methods; --methods may name one model only")
    photos = _photos(data)
    aligner = load_aligner(methods, None, "auto", "auto", None, many=True, threads=threads)
    say = status_line(True)
    console = Console(stderr=True)
    try:
        if protocol == "mosaic":
            from ..evaluate.mosaic_bench import run_mosaic_bench

            out = run_mosaic_bench(aligner, photos, n, seed, progress=say)
        else:
            from ..evaluate.stabilize_bench import run_shake_bench

            out = run_shake_bench(aligner, photos, n, seed, frames=SHAKE_FRAMES, progress=say)
    finally:
        if say:
            say("")
    if protocol == "mosaic":
        console.print(f"{len(out['sets'])} tile sets from {data}, seed {seed}")
        for r in out["sets"]:
            cells = "  ".join(f"{m} {_fmt(r[m]['mean_px'], '.2f')}" for m in ("ihn", "opencv-scans", "opencv-panorama"))
            console.print(f"  {r['set']:<44} {r['tiles']:>2} tiles, overlap {r['overlap']:.2f}: {cells}")
        for m, s in out["methods"].items():
            console.print(f"{m:<16} completed {s['completed']}/{s['sets']}  mean corner error {_fmt(s['mean_px'])} px"
                          f"  (on the {out['sets_all_complete']} sets all complete: "
                          f"{_fmt(s['mean_px_on_sets_all_complete'])} px)  {s['seconds_per_set']:.1f} s per set")
    else:
        console.print(f"{n} shaky sequences of {SHAKE_FRAMES} frames from {data}, seed {seed}")
        for m, s in out["methods"].items():
            console.print(f"{m:<14} residual jitter {s['jitter_px']:.3f} px   crop kept {100 * s['crop_kept']:.1f} %")
    if as_json:
        echo_json({"protocol": protocol, "data": data, "model": aligner.name, **out})
