"""``ihn bench``: how fast IHN runs here, next to SIFT+RANSAC on the same pairs."""

from __future__ import annotations

import click

from ._options import device_option, echo_json, engine_option, iters_option, model_options, precision_option

__all__ = ["bench"]


@click.command()
@model_options
@click.option("--random-init", is_flag=True,
              help="Time an untrained network of the --model preset (speed does not depend on the weights).")
@iters_option
@click.option("--pairs", "n_pairs", type=click.IntRange(1, 100_000), default=50, show_default=True, metavar="N",
              help="Timed pairs, one at a time.")
@click.option("--warmup", type=click.IntRange(0, 10_000), default=5, show_default=True, metavar="W",
              help="Untimed pairs first.")
@click.option("--batch-size", type=click.IntRange(1, 1024), default=1, show_default=True, metavar="B",
              help="Also measure batched throughput with this many pairs per forward (when > 1).")
@click.option("--images", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Cut the pairs from these images [default: the bundled example photo, or a random texture].")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the synthetic pairs.")
@device_option
@precision_option
@engine_option
@click.option("--threads", type=click.IntRange(1, 1024), default=None, metavar="T",
              help="CPU threads for the engine (torch, onnxruntime or OpenVINO) and OpenCV [default: their own defaults].")
@click.option("--no-baseline", is_flag=True, help="Skip SIFT+RANSAC.")
@click.option("--size", "size", default=None, metavar="WxH", callback=lambda ctx, p, v: _parse_size(v),
              help="Instead: time the full-resolution refinement (--refine fullres) on pairs of WxH px, "
              "next to SIFT+RANSAC on the same pairs.")
@click.option("--json", "as_json", is_flag=True, help="Also print the figures as one JSON object on stdout.")
def bench(model, weights, random_init, iters, n_pairs, warmup, batch_size, images, seed, device, precision, engine,
          threads, no_baseline, size, as_json):
    """Measure IHN's speed on synthetic 128x128 pairs, and SIFT+RANSAC's on the same pairs.

    After --warmup untimed pairs, each of --pairs pairs goes through the aligner one at a time
    (resize, network, frame change): frames per second, median and p90 latency. A second pass
    splits the network's time into encoder, correlation volume and iterations. With
    --batch-size B > 1, the batched throughput too. Peak memory is the process's peak RSS on
    CPU, the CUDA allocator's peak on a GPU. The table goes to stderr; --json prints the figures
    on stdout.

    With --size WxH, the full-resolution refinement instead: pairs of WxH px (the fullres
    protocol of `ihn compare`, from the same images), the refinement timed on its own from the
    network's answer, SIFT+RANSAC on the same pairs, interleaved; seconds per megapixel.

    \b
      ihn bench --random-init                     before trained weights exist
      ihn bench --model ihn-2s --device cuda --batch-size 32 --json
      ihn bench --size 1280x800 --pairs 10
    """
    import cv2

    from .. import evaluate as E

    if random_init and weights is not None:
        raise click.UsageError("--random-init and --weights are mutually exclusive")
    if random_init and engine in ("onnx", "openvino"):
        raise click.UsageError("--random-init runs the torch engine (an untrained network has no ONNX graph)")
    if threads is not None:
        cv2.setNumThreads(threads)
    aligner, weights_desc = _load(model, weights, random_init, device, precision, iters, engine, threads)
    src_images, origin = E.bench_images(images)
    if size is not None:
        _bench_fullres(aligner, weights_desc, src_images, origin, size, n_pairs, warmup, seed, iters, no_baseline,
                       as_json)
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
    if as_json:
        echo_json(_rounded(record))


def _threads(aligner, cv2) -> dict:
    """The threads each library runs with: ``{"torch", "onnxruntime", "openvino", "opencv"}`` (None: not loaded,
    or its default)."""
    torch_threads = None
    if aligner.engine.name == "torch":
        import torch

        torch_threads = torch.get_num_threads()
    graph_threads = getattr(aligner.engine, "threads", None)
    return {"torch": torch_threads, "onnxruntime": graph_threads if aligner.engine.name == "onnx" else None,
            "openvino": graph_threads if aligner.engine.name == "openvino" else None, "opencv": cv2.getNumThreads()}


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
    from ..fullres_pairs import pairs_of_size

    src, tgt, H_gt, names = pairs_of_size(src_images, n_pairs, seed, size)
    pairs = E.PairSet(src, tgt, H_gt, names, {"protocol": "fullres"})
    res = E.run_fullres_bench(aligner, pairs, warmup=min(warmup, 2), iters=iters, baseline=not no_baseline)
    record = {"model": aligner.name, "weights": weights_desc, "device": aligner.device,
              "engine": aligner.engine.name, "threads": _threads(aligner, cv2),
              "pairs": len(pairs), "pairs_from": origin, "seed": int(seed), "fullres": res}
    _fullres_table(record)
    if as_json:
        echo_json(_rounded(record))


def _fullres_table(r: dict) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    console = Console(stderr=True)
    f = r["fullres"]
    w, h = f["size"]
    console.print(f"[bold]ihn bench --size[/]  {r['pairs']} pairs {w}x{h} ({f['megapixels']:.2f} Mpx) from "
                  f"{r['pairs_from']}; start: {r['model']}; threads opencv {r['threads']['opencv']}")
    t = Table(title="one pair at a time", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    for col in ("method", "median ms", "p90 ms", "min ms", "s / Mpx"):
        t.add_column(col, justify="left" if col == "method" else "right", no_wrap=col == "method")
    lat = f["latency_ms"]
    t.add_row("full-resolution refinement", f"{lat['median']:.1f}", f"{lat['p90']:.1f}", f"{lat['min']:.1f}",
              f"{f['s_per_megapixel']:.3f}")
    b = f["baseline"]
    if b is not None:
        bl = b["latency_ms"]
        t.add_row(b["label"], f"{bl['median']:.1f}", f"{bl['p90']:.1f}", f"{bl['min']:.1f}",
                  f"{bl['median'] / 1000.0 / f['megapixels']:.3f}")
    console.print(t)
    console.print(f"refinement kept on {f['refined']} of {r['pairs']} pairs"
                  + ("" if f["ratio"] is None else f"; SIFT+RANSAC time / refinement time: {f['ratio']:.3g}"))


def _load(model, weights, random_init, device, precision, iters, engine, threads):
    """(aligner, how its weights were chosen: "random-init", the file, or "registry")."""
    from ..errors import ModelError
    from ._options import DEFAULT_MODEL, load_aligner

    if threads is not None and engine not in ("onnx", "openvino"):
        import torch  # the torch engine may run (auto falls back to it): its threads are set before it loads

        torch.set_num_threads(threads)
    if threads is not None:
        from ..engine import set_onnx_threads

        set_onnx_threads(threads)
    if random_init:
        import torch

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
        aligner = load_aligner(model, weights, device, precision, iters, engine, many=True)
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
    from rich import box
    from rich.console import Console
    from rich.table import Table

    console = Console(stderr=True)
    th = r["threads"]
    runtime = {"torch": "torch", "onnx": "onnxruntime", "openvino": "openvino"}[r["engine"]]
    engine_threads = f"{runtime} {th[runtime] or 'default'}"
    console.print(f"[bold]ihn bench[/]  model [bold]{r['model']}[/] (weights: {r['weights']}), {r['iters']} iterations")
    console.print(f"{r['engine']} engine ({r['engine_reason']}), {r['device']} {r['precision']} ({r['precision_reason']}), "
                  f"threads {engine_threads} / opencv {th['opencv']}; "
                  f"{r['pairs']} pairs 128x128 from {r['pairs_from']} after {r['warmup']} warm-up")
    t = Table(title="one pair at a time", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    for col in ("method", "fps", "median ms", "p90 ms", "min ms"):
        t.add_column(col, justify="left" if col == "method" else "right", no_wrap=col == "method")
    lat = r["latency_ms"]
    t.add_row(f"IHN {r['model']}", f"{r['fps']:.1f}", f"{lat['median']:.2f}", f"{lat['p90']:.2f}", f"{lat['min']:.2f}")
    b = r["baseline"]
    if b is not None:
        bl = b["latency_ms"]
        t.add_row(b["label"], f"{b['fps']:.1f}", f"{bl['median']:.2f}", f"{bl['p90']:.2f}", f"{bl['min']:.2f}")
    console.print(t)
    s = r["split_ms"]
    if s is not None:
        t = Table(title="IHN time per pair (median ms, separate pass)", title_justify="left", box=box.SIMPLE_HEAD,
                  pad_edge=False)
        for col in ("encoder", "corr volume", "iterations", "other", "total"):
            t.add_column(col, justify="right")
        t.add_row(*(f"{s[k]:.2f}" for k in ("encoder", "corr", "iters", "other", "total")))
        console.print(t)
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
        console.print(line)
