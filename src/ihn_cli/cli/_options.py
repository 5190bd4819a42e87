"""Options and helpers shared by the commands.

Heavy modules (the api, torch) are imported inside the helpers, never at import time, so a
command's ``--help`` stays cheap too.
"""

from __future__ import annotations

import functools
import json

import click

from ..limits import MAX_ITERS
from ..pipeline import CONFIDENCES, DEFAULT, INITS, MAX_PASSES, REFINES


__all__ = [
    "DEFAULT_MODEL",
    "model_options",
    "iters_option",
    "scales_option",
    "DEVICE",
    "device_option",
    "threads_option",
    "format_option",
    "precision_option",
    "engine_option",
    "aligner_options",
    "estimate_options",
    "load_aligner",
    "check_image_output",
    "check_outputs",
    "same_file",
    "echo_json",
]

# The model `ihn align` uses when neither --model nor --weights is given.
DEFAULT_MODEL = "ihn-1s"


def model_options(f):
    """``--model NAME | --weights FILE`` (exclusive). Passes ``model`` and ``weights`` (str or None)."""
    f = click.option(
        "--weights",
        metavar="FILE",
        default=None,
        help="A weights file (e.g. the output of `ihn train`) instead of a named model.",
    )(f)
    f = click.option(
        "--model",
        "-m",
        metavar="NAME",
        default=None,
        help=f"A registered model (see `ihn models`). Default: {DEFAULT_MODEL}.",
    )(f)

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        if kwargs.get("model") is not None and kwargs.get("weights") is not None:
            raise click.UsageError("--model and --weights are mutually exclusive")
        return f(*args, **kwargs)

    return wrapper


def iters_option(f):
    """``--iters K``: refinement iterations per scale; None = the model's default."""
    return click.option(
        "--iters",
        "-k",
        type=click.IntRange(1, MAX_ITERS),  # ihn_cli.limits: the paper shows IHN stable at 100
        default=None,
        metavar="K",
        help="Iterations per scale (default: the model's, usually 6).",
    )(f)


def scales_option(f):
    """``--scales 1|2``: run the first scale only, or both (2-scale models); None = all."""
    return click.option(
        "--scales",
        type=click.Choice(["1", "2"]),
        default=None,
        callback=lambda ctx, param, value: None if value is None else int(value),
        help="Scales to run: 1 = the coarse scale only (default: all the model has).",
    )(f)


class DeviceType(click.ParamType):
    """``--device``: ``auto`` (CUDA when available), ``cpu``, ``cuda`` or ``cuda:N``."""

    name = "device"

    def get_metavar(self, param, ctx=None):
        return "auto|cpu|cuda[:N]"

    def convert(self, value, param, ctx):
        text = str(value).strip().lower()
        kind, sep, index = text.partition(":")
        if text in ("auto", "cpu", "cuda") or (kind == "cuda" and sep and index.isdigit()):
            return text
        self.fail(f"'{value}' is not auto, cpu, cuda or cuda:N", param, ctx)


#: The one type of every command's ``--device``.
DEVICE = DeviceType()


def device_option(f):
    """``--device``, default ``auto`` (``ihn train`` has its own default, the same type)."""
    return click.option(
        "--device",
        type=DEVICE,
        default="auto",
        show_default=True,
        help="Where to run the network: auto = cuda when available, else cpu; cuda:N = the N-th GPU.",
    )(f)


def _threads_callback(ctx, param, value):
    """0 or unset -> None. A number is OpenCV's thread count from here on (process-wide, as OpenCV's
    pool is); the command hands it to the engine it opens."""
    if not value:
        return None
    import cv2

    cv2.setNumThreads(value)
    return value


def threads_option(f):
    """``--threads T``, the same on every command that computes; passes ``threads`` (int, or None)."""
    return click.option(
        "--threads",
        type=click.IntRange(0, 1024),
        default=None,
        metavar="T",
        callback=_threads_callback,
        help="CPU threads for the work: the network's engine (onnxruntime, OpenVINO or torch) and OpenCV "
        "[default: the libraries' own].",
    )(f)


def format_option(default: str, text_help: str, json_help: str):
    """``--format text|json`` (``text_help``, ``json_help``: what each writes) and its former
    spelling, a hidden ``--json`` flag that means ``--format json`` (a flag cannot be a former
    name of a choice, so it is an option of its own). Passes ``fmt``."""

    def deco(f):
        f = click.option("--json", "json_flag", is_flag=True, hidden=True)(f)
        f = click.option(
            "--format",
            "fmt",
            type=click.Choice(["text", "json"]),
            default=default,
            show_default=True,
            help=f"text: {text_help}; json: {json_help}",
        )(f)

        @functools.wraps(f)
        def wrapper(*args, **kwargs):
            if kwargs.pop("json_flag", False):
                kwargs["fmt"] = "json"
            return f(*args, **kwargs)

        return wrapper

    return deco


def precision_option(f):
    return click.option(
        "--precision",
        type=click.Choice(["auto", "fp32", "bf16", "int8"]),
        default="auto",
        show_default=True,
        help="Numeric precision of the network: auto = bf16 where the device computes it natively "
        "(GPUs from Ampere on, CPUs with AMX-BF16 or AVX512-BF16), else fp32; bf16 where the device has "
        "no native bf16 runs fp32 (with a warning) on the fastest engine; int8 = the model's int8 graph "
        "on the onnx engine where the CPU runs it faster (auto takes it where its accuracy was measured to hold).",
    )(f)


def engine_option(f):
    return click.option(
        "--engine",
        type=click.Choice(["auto", "onnx", "openvino", "torch"]),
        default="auto",
        show_default=True,
        help="What runs the network: onnx = the model's exported graph in onnxruntime (fp32, CPU, without "
        "torch); openvino = the same graph in OpenVINO (bf16 on a CPU with native bf16, else fp32; the "
        "openvino extra); torch = PyTorch (bf16 or fp32, CPU or CUDA, any --iters; the torch extra); "
        "auto = onnx where it can do what is asked, openvino (if installed) or torch for bf16 on a CPU "
        "with native bf16, else torch.",
    )(f)


def aligner_options(f):
    """All the options that choose and configure the network: model, iters, scales, device, precision, engine."""
    for deco in (engine_option, precision_option, device_option, scales_option, iters_option, model_options):
        f = deco(f)
    return f


def estimate_options(f):
    """``--init``, ``--passes``, ``--refine``, ``--confidence`` and ``--min-confidence`` (None = no minimum)."""
    f = click.option(
        "--min-confidence",
        type=click.FloatRange(0.0, 1.0),
        default=None,
        metavar="S",
        help="Fail with exit code 9, writing no output image, when the confidence score is below S.",
    )(f)
    f = click.option(
        "--confidence",
        "confidence",
        type=click.Choice(list(CONFIDENCES)),
        default=DEFAULT.confidence,
        show_default=True,
        help="Confidence of the answer (the estimated probability that it is within 1 px): fast = the "
        "score; full = the score and the forward-backward error (aligns both ways in one batch: twice "
        "the network's work).",
    )(f)
    f = click.option(
        "--refine",
        type=click.Choice(list(REFINES)),
        default=DEFAULT.refine,
        show_default=True,
        help="best: fullres, then ECC from its answer on images up to 256 px, kept where the agreement "
        "holds; fullres: refine the network's estimate at the images' own resolution (patch shifts by "
        "subpixel NCC, one robust fit; things that moved are outliers), from other starts where it is "
        "unsure (feature matches, the source turned and zoomed); ecc: OpenCV's ECC (capped at 1024 px); "
        "each is kept only when it finds enough support and improves the agreement.",
    )(f)
    f = click.option(
        "--passes",
        type=click.IntRange(1, MAX_PASSES),
        default=DEFAULT.passes,
        show_default=True,
        metavar="N",
        help="Network passes: each further pass aligns the source re-warped by the estimate so far "
        "(coarse to fine, for motion beyond the training range); one that lowers the NCC is dropped.",
    )(f)
    f = click.option(
        "--init",
        type=click.Choice(list(INITS)),
        default=DEFAULT.init,
        show_default=True,
        help="Start for large motion: features = pre-warp with a SIFT+RANSAC estimate; auto = only "
        "when that estimate is confident and beyond the network's training range.",
    )(f)
    return f


def load_aligner(model: str | None, weights: str | None, device: str, precision: str, iters: int | None,
                 engine: str = "auto", many: bool = False, threads: int | None = None):
    """An :class:`ihn_cli.api.Aligner` for ``--weights FILE`` (a weights file or an exported .onnx
    graph) or ``--model NAME`` (default model otherwise), on ``engine`` (``many``: for a batch, a
    sequence or a benchmark; ``threads``: the engine's CPU threads; see :func:`ihn_cli.engine.open_engine`).

    Raises ModelError (unknown or untrained name, an engine that cannot run or is not installed) or
    WeightsError (a bad file).
    """
    from ..api import Aligner

    settings = dict(device=device, precision=precision, iters=iters, engine=engine, many=many, threads=threads)
    if weights is not None:
        return Aligner.from_file(weights, **settings)
    return Aligner.from_pretrained(DEFAULT_MODEL if model is None else model, **settings)


def check_image_output(path: str | None, inputs=()) -> None:
    """Fail fast, before any work, on an output path that :func:`ihn_cli.imageio.write_image`
    would refuse or could not write (an unknown extension, a missing or unwritable directory),
    or that is one of the ``inputs`` (image paths; ``-`` = stdin is skipped). None = no output, fine.

    Raises OutputError (the same wording as ``write_image``).
    """
    if path is None:
        return
    from ..errors import OutputError
    from ..imageio import check_output_path

    check_output_path(path)
    for source in inputs:
        if source is not None and source != "-" and same_file(path, source):
            raise OutputError(f"cannot write '{path}': it is the input image '{source}'",
                              hint="writing it would replace the image read")


def check_outputs(outputs: dict, inputs=()) -> None:
    """:func:`check_image_output` for every ``{option: path}``, and no two options naming one file.

    Raises OutputError.
    """
    from ..errors import OutputError

    given = [(opt, path) for opt, path in outputs.items() if path is not None]
    for i, (opt, path) in enumerate(given):
        for other, other_path in given[:i]:
            if same_file(path, other_path):
                raise OutputError(f"{other} and {opt} name the same file '{path}'", hint="give each output its own file")
        check_image_output(path, inputs)


def same_file(a: str, b: str) -> bool:
    """Whether two paths name one file (the same inode when both exist, else the same real path)."""
    import os

    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        pass
    try:
        return os.path.realpath(a) == os.path.realpath(b)
    except (OSError, ValueError):
        return False


def echo_json(obj) -> None:
    """Write one JSON value as one line on stdout (click.echo flushes, so a pipe sees each line at once)."""
    click.echo(json.dumps(obj, allow_nan=False))

