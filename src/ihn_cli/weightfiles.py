"""Checks on the files that hold a model, before anything in them is used: a weights file,
a checkpoint or an ONNX graph is read only from a regular file of at most
:data:`~ihn_cli.limits.MAX_WEIGHTS_BYTES` bytes, and a graph's metadata must agree with itself and
with the graph. Every refusal is a one-line :class:`~ihn_cli.errors.WeightsError` (exit code 7).
This module does not import torch or onnxruntime.
"""

from __future__ import annotations

from pathlib import Path

from .errors import WeightsError

__all__ = ["read_weights_bytes", "check_weights_file", "check_graph_metadata"]


def read_weights_bytes(path, what: str = "weights file") -> bytes:
    """The bytes of a weights file, checkpoint or ONNX graph: a regular file of at most
    :data:`~ihn_cli.limits.MAX_WEIGHTS_BYTES` bytes.

    Raises:
        WeightsError: ``{what} 'PATH' not found``, ``... is a directory``, or
        ``cannot read {what} 'PATH': WHY`` (permissions, a FIFO or device, over the limit).
    """
    from .limits import MAX_WEIGHTS_BYTES
    from .textfiles import read_limited

    path = Path(path)
    label = f"{what} '{path}'"
    return read_limited(path, label, MAX_WEIGHTS_BYTES, WeightsError, missing=f"{label} not found",
                        directory=f"{label} is a directory")


def check_weights_file(path, what: str = "ONNX graph") -> None:
    """Refuse, before an engine opens it, a file :func:`read_weights_bytes` would refuse (missing,
    a directory, a FIFO or device, empty, over the limit), with the same WeightsError; reads nothing."""
    import stat

    from .errors import stat_or_none
    from .limits import MAX_WEIGHTS_BYTES, size_text
    from .textfiles import file_kind

    path = Path(path)
    label = f"{what} '{path}'"
    st = stat_or_none(path, str(path), WeightsError)
    if st is None:
        raise WeightsError(f"{label} not found")
    if stat.S_ISDIR(st.st_mode):
        raise WeightsError(f"{label} is a directory")
    if not stat.S_ISREG(st.st_mode):
        raise WeightsError(f"cannot read {label}: it is {file_kind(st.st_mode)}, not a regular file")
    if st.st_size == 0:
        raise WeightsError(f"{label} is empty")
    if st.st_size > MAX_WEIGHTS_BYTES:
        raise WeightsError(f"cannot read {label}: {size_text(st.st_size)}, more than the limit of "
                           f"{size_text(MAX_WEIGHTS_BYTES)}")


def check_graph_metadata(meta: dict, input_shapes: list, path) -> None:
    """Refuse an ONNX graph whose ``ihn_*`` metadata (as :func:`ihn_cli.export.checked_metadata`
    parses it) contradicts itself or the graph: a config out of range, ``ihn_scales`` not the
    config's, ``ihn_iters`` out of 1..:data:`~ihn_cli.limits.MAX_ITERS`, or inputs ``(B, 3, S, S)``
    whose S is not the config's ``image_size``. (The iteration count itself is not visible in the
    graph's interface: it is taken from the metadata.)

    Args:
        meta: the parsed metadata; input_shapes: the graph's input shapes (``[batch, 3, S, S]``, a
            dynamic axis as a name or None); path: the file, for messages.
    Raises:
        WeightsError: ``ONNX graph 'PATH' has metadata that contradicts ...``.
    """
    from .limits import MAX_ITERS

    where = f"ONNX graph '{path}'"
    config = meta.get("ihn_config")
    if not isinstance(config, dict):
        raise WeightsError(f"{where} has metadata whose ihn_config is not an object")
    from .weights import _check_config

    try:
        _check_config(config, Path(path))
    except WeightsError as e:
        raise WeightsError(e.message.replace(f"weights file '{path}'", where)) from None
    scales, iters = meta.get("ihn_scales"), meta.get("ihn_iters")
    if scales != config.get("scales", 1):
        raise WeightsError(f"{where} has metadata that contradicts itself: ihn_scales {scales}, "
                           f"config scales {config.get('scales', 1)}")
    if not isinstance(iters, int) or not 1 <= iters <= MAX_ITERS:
        raise WeightsError(f"{where} has metadata with ihn_iters {iters!r} (expected 1 to {MAX_ITERS})")
    size = config.get("image_size", 128)
    for shape in input_shapes:
        dims = list(shape)[2:]
        if len(shape) != 4 or any(isinstance(d, int) and d != size for d in dims):
            raise WeightsError(f"{where} has metadata that contradicts its graph: image_size {size}, "
                               f"graph inputs {list(shape)}")
