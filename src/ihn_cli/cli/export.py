"""``ihn export``: a model as one ONNX graph (the onnx engine's input)."""

from __future__ import annotations

import click

from ._options import echo_json, iters_option, model_options, threads_option

__all__ = ["export"]


@click.command()
@click.argument("model_name", required=False, metavar="[MODEL]")
@model_options
@click.option("-o", "--output", required=True, metavar="FILE", help="The .onnx file to write (atomically).")
@iters_option
@click.option("--precision", type=click.Choice(["auto", "fp32", "bf16", "int8"]), default="fp32", show_default=True,
              help="fp32 (auto: the same), or int8: the convolutions quantized, calibrated on pairs made from "
              "--calibration's photos. bf16 graphs are not written (OpenVINO runs the fp32 graph in bf16).")
@click.option("--calibration", metavar="DIR", default=None, type=click.Path(file_okay=False),
              help="With --precision int8: a folder of training photos (never the ones you evaluate on).")
@click.option("--calibration-pairs", type=click.IntRange(1, 100_000), default=None, metavar="N",
              help="With --precision int8: how many calibration pairs [default: 200].")
@threads_option
def export(model_name, model, weights, output, iters, precision, calibration, calibration_pairs, threads):
    """Export a model (MODEL, --model NAME or --weights FILE) as one ONNX graph.

    The graph holds the whole network: encoder, correlation volume, every iteration and the
    4-point DLT. Inputs src and tgt, (B, 3, 128, 128) float32 RGB in [0, 1] with any batch
    size B; output H (B, 3, 3), tgt_H_src in the 128 x 128 frame, and for -mov models mask
    (B, 1, h, w). Opset 18. The file's metadata records the config, the iterations, the sha256 of
    the weights it came from and ihn-cli's version; stdout gets them as one JSON object. The weights
    are stored as float16 and computed in float32 (half the file, the same arithmetic).
    Needs the train extra (pip install 'ihn-cli[train]'); takes a minute or more.
    With --precision int8 the graph's convolutions are then quantized to int8 (docs/int8.md):
    faster on CPUs with AVX2, VNNI or AMX; a few minutes more for the calibration.

    \b
      ihn export ihn-2s -o ihn-2s.onnx
      ihn export --weights runs/ihn-1s/ihn-1s.pt --iters 8 -o mine.onnx
      ihn export ihn-1s --precision int8 --calibration photos/train -o ihn-1s-int8.onnx
    """
    from ..export import export_onnx
    from ..atomic import check_writable
    from ..weights import load_named, load_weights, sha256_file

    if model_name is not None and (model is not None or weights is not None):
        raise click.UsageError("give the model once: MODEL, --model NAME or --weights FILE")
    if not output.endswith(".onnx"):
        raise click.UsageError(f"-o {output!r}: the output must end in .onnx")
    if precision == "bf16":
        raise click.UsageError("--precision bf16: export writes fp32 or int8 graphs (the openvino engine runs "
                               "an fp32 graph in bf16 where the CPU has native bf16)")
    if (precision == "int8") != (calibration is not None):
        raise click.UsageError("--precision int8 needs --calibration DIR, and --calibration needs --precision int8")
    if calibration_pairs is not None and calibration is None:
        raise click.UsageError("--calibration-pairs needs --calibration DIR")
    check_writable(output)  # before the minute of work
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    name = model_name or model
    if weights is not None:
        net, info = load_weights(weights)
    else:
        from ._options import DEFAULT_MODEL

        net, info = load_named(name or DEFAULT_MODEL)
    kw = dict(name=info.get("name") or name, iters=iters, source_sha256=info["sha256"])
    if precision == "int8":
        import tempfile

        from ..quantize import quantize_graph

        with tempfile.TemporaryDirectory(prefix="ihn-export-") as tmp:
            fp32 = f"{tmp}/fp32.onnx"
            export_onnx(net, info["config"], fp32, float16_weights=False, **kw)  # quantized from float32
            meta = quantize_graph(fp32, output, calibration, pairs=calibration_pairs)
    else:
        meta = export_onnx(net, info["config"], output, **kw)
    echo_json({"output": output, "sha256": sha256_file(output), **meta})
