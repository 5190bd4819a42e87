"""``ihn compare``: accuracy of IHN models and classical baselines on the same pairs."""

from __future__ import annotations

import click

from ._command import Command
from ._options import (check_image_output, device_option, echo_json, engine_option, format_option, iters_option,
                       precision_option, threads_option)

__all__ = ["PROTOCOLS", "compare"]

#: The sets of pairs made from photos (``--protocol``, here and in ``ihn bench``).
PROTOCOLS = ("synthetic", "fullres", "wide", "mosaic", "shake")

DEFAULT_METHODS = "ihn-1s,sift,orb,magsac"
# With --protocol fullres: `ihn align`'s default pipeline, the same network with ECC, and the baselines.
DEFAULT_FULLRES_METHODS = "ihn-1s+default,ihn-1s+p2+ecc,sift,magsac"
# With --protocol wide: `ihn align`'s default pipeline and the feature baselines, ASIFT among them.
DEFAULT_WIDE_METHODS = "ihn-1s+default,sift,magsac,asift"


@click.command(cls=Command, sections={
    "Pairs made from DIR": ("upscale", "pairs_per_image", "seed", "rho", "moving_objects"),
    "Network": ("iters", "batch_size", "device", "precision", "engine", "threads"),
})
@click.argument("data", required=False, type=click.Path(file_okay=False), metavar="[DIR]")
@click.option("--methods", default=None,
              help="Comma-separated: registered models (ihn-1s, ...), ihn:WEIGHTS_FILE, sift, orb, magsac, asift. "
              "A model alone is the network alone (one pass); suffixes add steps: +p2 (passes), +ecc, "
              "+fullres, +features, +auto, or +default (what `ihn align` runs), e.g. ihn-1s+p2+fullres. "
              f"[default: {DEFAULT_METHODS}; with --protocol fullres: {DEFAULT_FULLRES_METHODS}; "
              f"with --protocol wide: {DEFAULT_WIDE_METHODS}]")
@click.option("--protocol", type=click.Choice(PROTOCOLS), default="synthetic", show_default=True,
              help="Pairs from DIR: synthetic = the paper's 128x128 crops; fullres = pairs at the photos' own "
              "resolution with corners moved up to 25 %, lighting, gamma, blur, noise, JPEG and pasted objects; "
              "wide = two viewpoints of the photo: rotation up to 180 degrees, zoom 1/3 to 3, tilt up to 60 "
              "degrees, shift 25-60 %, the same lighting, blur, noise and JPEG. "
              "Or many images: mosaic = tile sets for `ihn stitch` and OpenCV's Stitcher; shake = shaky "
              "sequences for `ihn stabilize` and a vidstab-style baseline (--pairs: sets or sequences).")
@click.option("--pairs", "n_pairs", type=click.IntRange(1, 100_000), default=48, show_default=True, metavar="N",
              help="With --protocol fullres or wide: how many pairs (cycling through the photos).")
@click.option("--gt", "gt_list", metavar="LIST", default=None,
              help="Real pairs instead: each line SRC<TAB>TGT<TAB>H_FILE (paths relative to LIST's folder).")
@click.option("--plot", metavar="FILE.png", default=None,
              help="Write the cumulative distribution of the corner error (the paper's Fig. 4).")
@format_option("text", text_help="the table on stderr",
               json_help="the table on stderr and the figures as one JSON object on stdout")
@click.option("--upscale", type=click.FloatRange(1.0, 8.0), default=1.0, show_default=True, metavar="F",
              help="With --protocol fullres: enlarge each photo by F first (a set of larger images).")
@click.option("--pairs-per-image", type=click.IntRange(1, 100_000), default=10, show_default=True, metavar="N",
              help="Synthetic pairs cut from each image of DIR.")
@click.option("--seed", type=int, default=1234, show_default=True, metavar="S",
              help="Seed of the pairs (1234 = ihn train's validation set).")
@click.option("--rho", type=click.FloatRange(1, 56), default=32.0, show_default=True, metavar="PX",
              help="Maximum corner shift of the synthetic pairs, px.")
@click.option("--moving-objects", is_flag=True,
              help="Paste 1-3 patches of other images onto each synthetic source (the IHN-mov setting).")
@iters_option
@click.option("--batch-size", type=click.IntRange(1, 1024), default=1, show_default=True, metavar="B",
              help="Pairs per network forward (ms per pair is then the batch's time shared).")
@device_option
@precision_option
@engine_option
@threads_option
def compare(data, methods, protocol, n_pairs, gt_list, plot, fmt, upscale, pairs_per_image, seed, rho, moving_objects,
            iters, batch_size, device, precision, engine, threads):
    """Compare methods on the same pairs: MACE, median, p90, < 1 px, < 3 px, failures, ms per pair.

    The pairs are synthetic, made from the images in DIR with the paper's protocol (each
    image resized to 320x240, a 128x128 crop, corners moved by up to --rho px, a fixed --seed),
    or, with --protocol fullres, pairs at the photos' own resolution (see `ihn_cli.evaluate.fullres_protocol`:
    the target a crop of the photo, the source a region whose corners move by up to 25 % of the
    size, with independent lighting, gamma, blur, noise and JPEG 60-90 on each side and 1-3
    people-sized objects pasted on the source; --pairs, --upscale, --seed), or, with --protocol
    wide, two far-apart viewpoints of each photo (`ihn_cli.evaluate.wide_protocol`: rotation up to
    180 degrees, zoom 1/3 to 3, a camera tilted up to 60 degrees, the view shifted by 25-60 %, the
    same lighting, blur, noise and JPEG; the error measured on a grid of the overlap, and each
    method's pairs over 10 px, those a baseline has under 3 px and it not, those over 10 px that
    some method has under 3 px), or real pairs with ground truth (--gt LIST), scored at the
    images' full resolution.
    H_FILE is OpenCV FileStorage XML/YAML, plain text (9 numbers, e.g. Oxford's H1to2p) or
    JSON (a "homography" field), and maps SRC pixels to TGT pixels. A failed estimate counts
    as the identity and as a failure. Errors are the average corner error (ACE) in target pixels.

    \b
      ihn compare my_photos/ --methods ihn-1s,ihn-2s,sift --plot cdf.png
      ihn compare my_photos/ --protocol fullres --pairs 24
      ihn compare my_photos/ --protocol wide --pairs 24 --format json
      ihn compare --gt pairs.tsv --methods ihn-2s,sift --format json
    """
    from .. import evaluate as E

    if protocol in ("mosaic", "shake"):  # many images per case: cli/compare_many.py
        from .compare_many import compare_many

        return compare_many(protocol, data, n_pairs, seed, methods, fmt == "json", threads)
    if (data is None) == (gt_list is None):
        raise click.UsageError("give DIR (synthetic pairs) or --gt LIST (real pairs), not both" if data
                               else "give DIR (synthetic pairs) or --gt LIST (real pairs)")
    check_image_output(plot)
    # Methods first: a bad name fails before any pairs are made.
    if methods is None:
        defaults = {"fullres": DEFAULT_FULLRES_METHODS, "wide": DEFAULT_WIDE_METHODS}
        methods = defaults.get(protocol, DEFAULT_METHODS) if gt_list is None else DEFAULT_METHODS
    chosen = E.resolve_methods(methods, device=device, precision=precision, iters=iters, engine=engine,
                               threads=threads)
    if gt_list is not None:
        pairs = E.read_gt_list(gt_list)
        subtitle = f"{_n_pairs(len(pairs), 'real')} from {gt_list}, full resolution"
    elif protocol == "fullres":
        pairs = E.fullres_pair_set(data, n_pairs, seed, upscale=upscale)
        scaled = f" upscaled {upscale:g}x" if upscale != 1 else ""
        (w0, h0), (w1, h1) = _size_range(pairs)
        subtitle = (f"{_n_pairs(len(pairs), 'full-resolution')} from {data}{scaled}: {w0}x{h0} to {w1}x{h1}, "
                    f"corners moved up to 25 %, seed {seed}")
    elif protocol == "wide":
        pairs = E.wide_pair_set(data, n_pairs, seed)
        (w0, h0), (w1, h1) = _size_range(pairs)
        subtitle = (f"{_n_pairs(len(pairs), 'wide-baseline')} from {data}: {w0}x{h0} to {w1}x{h1}, rotation up to "
                    f"180 deg, zoom 1/3-3, tilt up to 60 deg, shift 25-60 %, seed {seed}; error on a grid of the overlap")
    else:
        from ..data import load_folder

        images, _ = load_folder(data)
        pairs = E.synthetic_pairs(images, pairs_per_image, seed, rho=rho, moving_objects=moving_objects)
        subtitle = (f"{_n_pairs(len(pairs), 'synthetic')} from {data}: 128x128, rho {rho:g} px, "
                    f"{pairs_per_image} per image, seed {seed}" + (", moving objects" if moving_objects else ""))

    with _Progress(len(pairs)) as factory:
        results = E.evaluate_methods(chosen, pairs, iters=iters, batch_size=batch_size, progress_factory=factory)
    wide = protocol == "wide" and gt_list is None
    if wide:  # the pair-by-pair counts against the baselines
        versus = E.head_to_head({r["method"]: r["ace"] for r in results},
                                [r["method"] for r in results if r["kind"] == "baseline"])
        for r in results:
            r.update(versus[r["method"]])
    if plot is not None:
        E.write_cdf_plot(plot, results, subtitle=subtitle,
                         error="mean error over the overlap" if wide else "average corner error")
    _table(results, subtitle, _WIDE_FIGURES if wide else _FIGURES)
    if wide:
        from ._tables import console

        console().print(f"lost: pairs a baseline has under {E.SOLVED_PX:g} px and the method not; missed: pairs "
                        f"over {E.WRONG_PX:g} px that some method has under {E.SOLVED_PX:g} px")
    if fmt == "json":
        ihn = next((m.aligner for m in chosen if m.aligner is not None), None)
        echo_json({
            "pairs": len(pairs),
            "data": data,
            "gt": gt_list,
            **pairs.info,
            "engine": ihn.engine.name if ihn is not None else None,
            "device": ihn.device if ihn is not None else None,
            "precision": ihn.precision if ihn is not None else None,
            "precision_reason": ihn.precision_reason if ihn is not None else None,
            "methods": results,
            "plot": plot,
        })


def _size_range(pairs) -> tuple:
    """The smallest and the largest source size ``(w, h)`` of ``pairs``, by area."""
    sizes = sorted({s.shape[1::-1] for s in pairs.src}, key=lambda wh: wh[0] * wh[1])
    return sizes[0], sizes[-1]


def _n_pairs(n: int, kind: str) -> str:
    return f"{n} {kind} pair" + ("" if n == 1 else "s")


class _Progress:
    """A rich progress bar on stderr, one task per method; gives ``evaluate_methods`` its callbacks."""

    def __init__(self, total: int):
        self.total = total

    def __enter__(self):
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        console = Console(stderr=True)
        self.p = None
        if console.is_terminal:  # a bar in a log file or a pipe is only noise
            self.p = Progress(TextColumn("{task.description:<16}"), BarColumn(), MofNCompleteColumn(),
                              TimeElapsedColumn(), console=console, transient=True)
            self.p.__enter__()
        return self.factory

    def factory(self, method):
        if self.p is None:
            return None
        task = self.p.add_task(method.label, total=self.total)
        return lambda n: self.p.advance(task, n)

    def __exit__(self, *exc):
        if self.p is not None:
            self.p.__exit__(*exc)


# The figure columns of the table, and how each is written from a result.
_FIGURES = (
    ("MACE", lambda r: f"{r['mace']:.2f}"),
    ("median", lambda r: f"{r['median']:.2f}"),
    ("p90", lambda r: f"{r['p90']:.2f}"),
    ("<1px", lambda r: f"{100 * r['under_1px']:.1f}%"),
    ("<3px", lambda r: f"{100 * r['under_3px']:.1f}%"),
    ("failures", lambda r: f"{r['failures']}/{r['n']}"),
    ("ms/pair", lambda r: f"{r['ms_per_pair']:.2f}"),
)
# With --protocol wide: counts of pairs, the head-to-head counts (evaluate.head_to_head), seconds.
_WIDE_FIGURES = (
    ("MACE", lambda r: f"{r['mace']:.2f}"),
    ("median", lambda r: f"{r['median']:.2f}"),
    ("<1px", lambda r: f"{round(r['under_1px'] * r['n'])}"),
    ("<3px", lambda r: f"{round(r['under_3px'] * r['n'])}"),
    (">10px", lambda r: f"{r['over_10px']}"),
    ("lost", lambda r: f"{r['lost']}"),
    ("missed", lambda r: f"{r['missed']}"),
    ("s/pair", lambda r: f"{r['ms_per_pair'] / 1000.0:.2f}"),
)


def _table(results: list, subtitle: str, figures=_FIGURES) -> None:
    """The results on stderr in the widest layout that fits the terminal: one table with the
    pipelines; the table with the pipelines as notes below it; one block per method."""
    from rich.console import Group
    from rich.text import Text

    from ._tables import console, key_values, print_fitting, table

    con = console()
    con.print(subtitle)
    heads = [name for name, _ in figures]
    figures = [[fmt(r) for _, fmt in figures] for r in results]
    wide = table(["method", "pipeline", *heads],
                 [[r["label"], r["pipeline"] or "-", *f] for r, f in zip(results, figures)], text=2)
    notes = [Text(f"{r['label']}: {r['pipeline']}", overflow="fold") for r in results if r["pipeline"]]
    compact = Group(table(["method", *heads], [[r["label"], *f] for r, f in zip(results, figures)],
                          wrap=("method",)), *notes)
    blocks = Group(*(key_values(r["label"] + (f" ({r['pipeline']})" if r["pipeline"] else ""), zip(heads, f))
                     for r, f in zip(results, figures)))
    print_fitting(con, wide, compact, blocks)
