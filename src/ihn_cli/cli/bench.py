"""``ihn bench``: how fast IHN runs here, next to SIFT+RANSAC (the network, the refinement) or
SIFT+MAGSAC++ (the whole default pipeline) on the same pairs."""

from __future__ import annotations

import click

from ._command import Command
from ._options import (device_option, echo_json, engine_option, format_option, iters_option, model_options,
                       precision_option, threads_option)
from .compare import PROTOCOLS

__all__ = ["DEFAULT_SIZE_PAIRS", "bench"]

#: --pairs' default with --size (each pair runs the whole pipeline).
DEFAULT_SIZE_PAIRS = 10


@click.command(cls=Command, sections={
    "Advanced": ("iters", "warmup", "batch_size", "images", "seed", "device", "precision", "threads", "protocol"),
})
@model_options
@click.option("--random-init", is_flag=True,
              help="Time an untrained network of the --model preset (speed does not depend on the weights).")
@iters_option
@click.option("--pairs", "n_pairs", type=click.IntRange(1, 100_000), default=50, show_default=True, metavar="N",
              help="Timed pairs, one at a time [default with --size: 10].")
@click.option("--warmup", type=click.IntRange(0, 10_000), default=5, show_default=True, metavar="W",
              help="Untimed pairs first.")
@click.option("--batch-size", type=click.IntRange(1, 1024), default=1, show_default=True, metavar="B",
              help="Also measure batched throughput with this many pairs per forward (when > 1).")
@click.option("--images", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Cut the pairs from these images [default: the bundled example photo, or a random texture].")
@click.option("--seed", type=int, default=0, show_default=True, metavar="S", help="Seed of the synthetic pairs.")
@device_option
@precision_option
@engine_option
@threads_option
@click.option("--no-baseline", is_flag=True, help="Skip SIFT+RANSAC.")
@click.option("--size", "size", default=None, metavar="WxH", callback=lambda ctx, p, v: _parse_size(v),
              help="Instead: time the whole default pipeline (what `ihn align` runs) on pairs of WxH px, "
              "next to SIFT+MAGSAC++ on the same pairs.")
@click.option("--fullres", "fullres", default=None, metavar="WxH", callback=lambda ctx, p, v: _parse_size(v),
              help="Instead: time the full-resolution refinement alone (--refine fullres) on pairs of WxH px, "
              "next to SIFT+RANSAC on the same pairs.")
@click.option("--protocol", type=click.Choice(PROTOCOLS), default=None,
              help="With --size: the pairs, fullres (the default: as most pairs look) or wide (two far-apart "
              "viewpoints), as `ihn compare --protocol`.")
@format_option("text", text_help="the tables on stderr",
               json_help="the tables on stderr and the figures as one JSON object on stdout")
def bench(model, weights, random_init, iters, n_pairs, warmup, batch_size, images, seed, device, precision, engine,
          threads, no_baseline, size, fullres, protocol, fmt):
    """Measure IHN's speed on synthetic 128x128 pairs, and SIFT+RANSAC's on the same pairs.

    After --warmup untimed pairs, each of --pairs pairs goes through the aligner one at a time
    (resize, network, frame change): frames per second, median and p90 latency. A second pass
    splits the network's time into encoder, correlation volume and iterations. With
    --batch-size B > 1, the batched throughput too. Peak memory is the process's peak RSS on
    CPU, the CUDA allocator's peak on a GPU. The tables go to stderr; --format json prints the
    figures on stdout too.

    With --size WxH, the whole default pipeline instead (what `ihn align` runs: network passes,
    the refinement and its other candidates, the confidence), from the two arrays to the answer, on pairs
    of WxH px (the fullres protocol of `ihn compare`, or --protocol wide, from the photos of
    --images at their own size), SIFT+MAGSAC++ on the same pairs, interleaved: median and p90
    seconds and their ratios.

    With --fullres WxH, the full-resolution refinement alone: pairs of WxH px (the fullres
    protocol, from the same images), the refinement timed on its own from the network's answer,
    SIFT+RANSAC on the same pairs, interleaved; seconds per megapixel.

    \b
      ihn bench --random-init                     before trained weights exist
      ihn bench --model ihn-2s --device cuda --batch-size 32 --format json
      ihn bench --size 1024x1024 --images my_photos/ --threads 2
      ihn bench --fullres 1280x800 --pairs 10
    """
    import cv2

    from .. import evaluate as E

    if random_init and weights is not None:
        raise click.UsageError("--random-init and --weights are mutually exclusive")
    if random_init and engine in ("onnx", "openvino"):
        raise click.UsageError("--random-init runs the torch engine (an untrained network has no ONNX graph)")
    if size is not None and fullres is not None:
        raise click.UsageError("--size and --fullres are mutually exclusive")
    if protocol is not None and (size is None or protocol not in ("fullres", "wide")):
        raise click.UsageError("--protocol goes with --size: fullres or wide")
    aligner, weights_desc = _load(model, weights, random_init, device, precision, iters, engine, threads)
    if size is not None:
        if click.get_current_context().get_parameter_source("n_pairs") == click.core.ParameterSource.DEFAULT:
            n_pairs = DEFAULT_SIZE_PAIRS
        _bench_pipeline(aligner, weights_desc, images, size, protocol or "fullres", n_pairs, warmup, seed, iters,
                        no_baseline, fmt == "json")
        return
    src_images, origin = E.bench_images(images)
    if fullres is not None:
        _bench_fullres(aligner, weights_desc, src_images, origin, fullres, n_pairs, warmup, seed, iters, no_baseline,
                       fmt == "json")
        return
    per_image = -(-(n_pairs) // len(src_images))  # ceil
    pairs = E.synthetic_pairs(src_images, per_image, seed, limit=n_pairs)
    run_iters = iters if iters is not None else aligner.iters

    res = E.run_bench(aligner, pairs, warmup=warmup, iters=iters, batch_size=batch_size, baseline=not no_baseline)
    record = {
        "model": aligner.name,
        "weights": weights_desc,
        "config": aligner.config,
        "engine": aligner.engine.name,
        "engine_reason": aligner.engine_reason,
        "device": aligner.device,
        "precision": aligner.precision,
        "precision_reason": aligner.precision_reason,
        "threads": _threads(aligner, cv2),
        "iters": int(run_iters),
        "pairs": len(pairs),
        "warmup": int(warmup),
        "pair_size": [128, 128],
        "pairs_from": origin,
        "seed": int(seed),
        **res,
    }
    _table(record)
    if fmt == "json":
        echo_json(_rounded(record))


def _threads(aligner, cv2) -> dict:
    """The threads each library runs with: ``{"torch", "onnxruntime", "openvino", "opencv"}`` (None: not loaded,
    or its default)."""
    runtime = {"torch": "torch", "onnx": "onnxruntime", "openvino": "openvino"}
    threads = {name: None for name in runtime.values()}
    threads[runtime[aligner.engine.name]] = getattr(aligner.engine, "threads", None)
    return {**threads, "opencv": cv2.getNumThreads()}


def _parse_size(value):
    """``"WxH"`` -> ``(w, h)``; None stays None."""
    if value is None:
        return None
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"'{value}' is not WxH, e.g. 1280x800") from None
    if not (32 <= w <= 16384 and 32 <= h <= 16384):
        raise click.BadParameter(f"'{value}': each side must be from 32 to 16384 px")
    return w, h


def _bench_fullres(aligner, weights_desc, src_images, origin, size, n_pairs, warmup, seed, iters, no_baseline,
                   as_json):
    import cv2

    from .. import evaluate as E
    from ..evaluate.fullres_protocol import pairs_of_size

    src, tgt, H_gt, names = pairs_of_size(src_images, n_pairs, seed, size)
    pairs = E.PairSet(src, tgt, H_gt, names, {"protocol": "fullres"})
    res = E.run_fullres_bench(aligner, pairs, warmup=min(warmup, 2), iters=iters, baseline=not no_baseline)
    record = {"model": aligner.name, "weights": weights_desc, "device": aligner.device,
              "engine": aligner.engine.name, "threads": _threads(aligner, cv2),
              "pairs": len(pairs), "pairs_from": origin, "seed": int(seed), "fullres": res}
    _fullres_table(record)
    if as_json:
        echo_json(_rounded(record))


def _bench_pipeline(aligner, weights_desc, images, size, protocol, n_pairs, warmup, seed, iters, no_baseline,
                    as_json):
    import cv2

    from .. import evaluate as E
    from ..evaluate.pairs import read_photos
    from ..pipeline import DEFAULT

    if images is not None:
        photos, origin = read_photos(images), images
    else:
        photos, origin = E.bench_images(None)
    if protocol == "wide":
        src, tgt, H_gt, names, points, _ = E.wide_pairs_of_size(photos, n_pairs, seed, size)
        pairs = E.PairSet(src, tgt, H_gt, names, {"protocol": "wide"}, points)
    else:
        src, tgt, H_gt, names = E.pairs_of_size(photos, n_pairs, seed, size)
        pairs = E.PairSet(src, tgt, H_gt, names, {"protocol": "fullres"})
    res = E.run_pipeline_bench(aligner, pairs, warmup=min(warmup, 1), iters=iters, baseline=not no_baseline)
    record = {"model": aligner.name, "weights": weights_desc, "device": aligner.device, "engine": aligner.engine.name,
              "precision": aligner.precision, "threads": _threads(aligner, cv2), "pairs": len(pairs),
              "pairs_from": origin, "protocol": protocol, "seed": int(seed),
              "pipeline": DEFAULT.describe() + f", confidence {DEFAULT.confidence}", "size_bench": res}
    _size_table(record)
    if as_json:
        echo_json(_rounded(record))


def _size_table(r: dict) -> None:
    import numpy as np

    from ._tables import console

    con = console()
    f = r["size_bench"]
    w, h = f["size"]
    con.print(f"[bold]ihn bench --size[/]  {r['pairs']} {r['protocol']} pairs {w}x{h} from {r['pairs_from']}; "
              f"{r['model']} ({r['engine']}, {r['device']} {r['precision']}); threads opencv {r['threads']['opencv']}; "
              f"default pipeline: {r['pipeline']}")

    def row(label, x):
        s, e = x["seconds"], np.asarray(x["errors_px"])
        return [label, f"{s['median']:.2f}", f"{s['p90']:.2f}", f"{s['min']:.2f}", f"{np.median(e):.2f}",
                f"{int(np.sum(e < 3))}/{len(e)}"]

    rows = [row("default pipeline", f)]
    if f["baseline"] is not None:
        rows.append(row(f["baseline"]["label"], f["baseline"]))
    _print_rows(con, "one pair at a time, interleaved",
                ["method", "median s", "p90 s", "min s", "median px", "< 3 px"], rows)
    if f["ratio"] is not None:
        con.print(f"default pipeline time / SIFT+MAGSAC++ time: median {f['ratio']['median']:.3g}, "
                  f"p90 {f['ratio']['p90']:.3g}")


def _fullres_table(r: dict) -> None:
    from ._tables import console

    con = console()
    f = r["fullres"]
    w, h = f["size"]
    con.print(f"[bold]ihn bench --fullres[/]  {r['pairs']} pairs {w}x{h} ({f['megapixels']:.2f} Mpx) from "
              f"{r['pairs_from']}; start: {r['model']}; threads opencv {r['threads']['opencv']}")
    lat = f["latency_ms"]
    rows = [["full-resolution refinement", f"{lat['median']:.1f}", f"{lat['p90']:.1f}", f"{lat['min']:.1f}",
             f"{f['s_per_megapixel']:.3f}"]]
    b = f["baseline"]
    if b is not None:
        bl = b["latency_ms"]
        rows.append([b["label"], f"{bl['median']:.1f}", f"{bl['p90']:.1f}", f"{bl['min']:.1f}",
                     f"{bl['median'] / 1000.0 / f['megapixels']:.3f}"])
    _print_rows(con, "one pair at a time", ["method", "median ms", "p90 ms", "min ms", "s / Mpx"], rows)
    con.print(f"refinement kept on {f['refined']} of {r['pairs']} pairs"
              + ("" if f["ratio"] is None else f"; SIFT+RANSAC time / refinement time: {f['ratio']:.3g}"))


def _print_rows(con, title: str, heads: list, rows: list) -> None:
    """A table of named rows, or (on a narrow terminal) one block per row."""
    from rich.console import Group

    from ._tables import key_values, print_fitting, table

    blocks = Group(title, *(key_values(row[0], zip(heads[1:], row[1:])) for row in rows))
    print_fitting(con, table(heads, rows, title=title, wrap=("method",)), blocks)


def _load(model, weights, random_init, device, precision, iters, engine, threads):
    """(aligner, how its weights were chosen: "random-init", the file, or "registry")."""
    from ..errors import ModelError
    from ._options import DEFAULT_MODEL, load_aligner

    if random_init:
        from .. import host

        if not host.detect().has("torch"):
            raise host.missing("torch", "--random-init")
        import torch

        if threads is not None:
            torch.set_num_threads(threads)
        from ..api import Aligner
        from ..model import PRESETS, build_model

        name = DEFAULT_MODEL if model is None else model
        if name not in PRESETS:
            raise ModelError(f"unknown model '{name}'", hint="presets: " + ", ".join(PRESETS))
        torch.manual_seed(0)
        config = dict(PRESETS[name])
        return Aligner(build_model(config), config, name=name, device=device, precision=precision,
                       iters=iters), "random-init"
    try:
        aligner = load_aligner(model, weights, device, precision, iters, engine, many=True, threads=threads)
    except ModelError as e:
        if "no trained weights" in e.message:
            raise ModelError(e.message, hint=(e.hint or "") + "; or time an untrained network with --random-init")
        raise
    return aligner, weights if weights is not None else "registry"


def _rounded(obj, nd: int = 4):
    """Floats rounded for the JSON record (timings do not carry 16 digits)."""
    if isinstance(obj, float):
        return round(obj, nd)
    if isinstance(obj, dict):
        return {k: _rounded(v, nd) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rounded(v, nd) for v in obj]
    return obj


def _table(r: dict) -> None:
    from ._tables import console, key_values, print_fitting, table

    con = console()
    th = r["threads"]
    runtime = {"torch": "torch", "onnx": "onnxruntime", "openvino": "openvino"}[r["engine"]]
    engine_threads = f"{runtime} {th[runtime] or 'default'}"
    con.print(f"[bold]ihn bench[/]  model [bold]{r['model']}[/] (weights: {r['weights']}), {r['iters']} iterations")
    con.print(f"{r['engine']} engine ({r['engine_reason']}), {r['device']} {r['precision']} ({r['precision_reason']}), "
              f"threads {engine_threads} / opencv {th['opencv']}; "
              f"{r['pairs']} pairs 128x128 from {r['pairs_from']} after {r['warmup']} warm-up")
    lat = r["latency_ms"]
    rows = [[f"IHN {r['model']}", f"{r['fps']:.1f}", f"{lat['median']:.2f}", f"{lat['p90']:.2f}", f"{lat['min']:.2f}"]]
    b = r["baseline"]
    if b is not None:
        bl = b["latency_ms"]
        rows.append([b["label"], f"{b['fps']:.1f}", f"{bl['median']:.2f}", f"{bl['p90']:.2f}", f"{bl['min']:.2f}"])
    _print_rows(con, "one pair at a time", ["method", "fps", "median ms", "p90 ms", "min ms"], rows)
    s = r["split_ms"]
    if s is not None:
        title = "IHN time per pair (median ms, separate pass)"
        heads = ["encoder", "corr volume", "iterations", "other", "total"]
        cells = [f"{s[k]:.2f}" for k in ("encoder", "corr", "iters", "other", "total")]
        print_fitting(con, table(heads, [cells], title=title, text=0), key_values(title, zip(heads, cells)))
    lines = []
    if r["batched"] is not None:
        bt = r["batched"]
        lines.append(f"batched: {bt['pairs_per_s']:.1f} pairs/s at batch size {bt['batch_size']}")
    mem = r["peak_memory"]
    lines.append(f"peak memory: {mem['mib']:.0f} MiB ({mem['what']})")
    if r["ratio"] is not None:
        lines.append(f"IHN fps / SIFT+RANSAC fps: {r['ratio']:.3g}"
                     + (f" (SIFT failures: {b['failures']})" if b["failures"] else ""))
    for line in lines:
        con.print(line)
