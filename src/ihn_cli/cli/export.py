"""``ihn export``: a model as one ONNX graph (the onnx engine's input)."""

from __future__ import annotations

import click

from ._options import echo_json, iters_option, model_options

__all__ = ["export"]


@click.command()
@click.argument("model_name", required=False, metavar="[MODEL]")
@model_options
@click.option("-o", "--output", required=True, metavar="FILE", help="The .onnx file to write (atomically).")
@iters_option
def export(model_name, model, weights, output, iters):
    """Export a model (MODEL, --model NAME or --weights FILE) as one ONNX graph.

    The graph holds the whole network: encoder, correlation volume, every iteration and the
    4-point DLT. Inputs src and tgt, (B, 3, 128, 128) float32 RGB in [0, 1] with any batch
    size B; output H (B, 3, 3), tgt_H_src in the 128 x 128 frame, and for -mov models mask
    (B, 1, h, w). Opset 18. The file's metadata records the config, the iterations, the sha256 of
    the weights it came from and ihn-cli's version; stdout gets them as one JSON object.
    Needs the train extra (pip install 'ihn-cli[train]'); takes a minute or more.

    \b
      ihn export ihn-2s -o ihn-2s.onnx
      ihn export --weights runs/ihn-1s/ihn-1s.pt --iters 8 -o mine.onnx
    """
    from ..export import export_onnx
    from ..atomic import check_writable
    from ..weights import load_named, load_weights, sha256_file

    if model_name is not None and (model is not None or weights is not None):
        raise click.UsageError("give the model once: MODEL, --model NAME or --weights FILE")
    if not output.endswith(".onnx"):
        raise click.UsageError(f"-o {output!r}: the output must end in .onnx")
    check_writable(output)  # before the minute of work
    name = model_name or model
    if weights is not None:
        net, info = load_weights(weights)
    else:
        from ._options import DEFAULT_MODEL

        net, info = load_named(name or DEFAULT_MODEL)
    meta = export_onnx(net, info["config"], output, name=info.get("name") or name, iters=iters,
                       source_sha256=info["sha256"])
    echo_json({"output": output, "sha256": sha256_file(output), **meta})
