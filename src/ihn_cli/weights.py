"""Weights files and the model registry.

Weights file
------------
A weights file is ``torch.save`` of one plain dict (no classes, so it loads with
``weights_only=True``)::

    {"format": "ihn-cli-weights", "version": 1,
     "name": "ihn-1s",                      # the model's name
     "config": {...},                       # the build_model config (JSON-able)
     "state_dict": {key: Tensor},           # float tensors stored as float32, on the CPU
     "meta": {...},                         # provenance: data, steps, pairs seen, batch, hardware, ...
     "tensors_sha256": "<hex>"}             # tensors_sha256(state_dict), checked when loading

It is self-describing, so the output of ``ihn train`` works as ``--weights FILE``. Files are
only ever read with ``torch.load(..., weights_only=True)``: loading never runs code from the file.
``tensors_sha256`` catches damage inside a tensor that still unpickles (zeroed bytes, a flipped
bit); a file without it (written before the field existed) still loads.

Registry
--------
``registry.json`` in the weights folder lists the known models::

    {"models": {"ihn-1s": {"file": "ihn-1s.onnx" | null, "sha256": "<hex>" | null,
                           "config": {...}, "provenance": {...}, "accuracy": {...},
                           "description": "..."}, ...}}

``file`` is relative to the weights folder, and null until the model is trained: a weights file,
or (the shipped models) the model's exported graph, which carries its weights
(:mod:`ihn_cli.graphweights`) and is then also its ``onnx`` graph, so one file serves every engine.
The weights folder is ``$IHN_WEIGHTS_DIR`` when that is set, else the repository's top-level
``weights/`` folder, found relative to this file (``src/ihn_cli/../../weights``). A wheel carries
a copy of that folder as package data, ``ihn_cli/_weights/`` (pyproject.toml maps it onto
``weights/``), which is used when it exists.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import pickletools
import warnings
from pathlib import Path

from .atomic import write_bytes
from .errors import WeightsError
from .registry import (list_models, plain_json, read_registry, register, register_onnx, registry_path,
                       resolve, resolve_onnx, weights_dir)

__all__ = [
    "FORMAT",
    "VERSION",
    "weights_dir",
    "registry_path",
    "read_registry",
    "list_models",
    "resolve",
    "resolve_onnx",
    "register",
    "register_onnx",
    "save_weights",
    "load_weights",
    "load_named",
    "sha256_file",
    "tensors_sha256",
    "check_tensors",
    "read_torch_file",
]

FORMAT = "ihn-cli-weights"
VERSION = 1

# Leading bytes of torch.save files: a zip local-file header, or pickle's PROTO opcode.
_ZIP_MAGIC = b"PK\x03\x04"
_PICKLE_PROTO = 0x80

# How many offending keys an architecture-mismatch message names before "(+N more)".
_MAX_KEYS_SHOWN = 4


# ----------------------------------------------------------------------------------------------
# small helpers


def sha256_file(path) -> str:
    """The sha256 of a file's bytes, as lowercase hex.

    The file (a model: a few MB) is read whole and hashed in one call: both release the GIL, so
    on a thread (:class:`ihn_cli.engine.OnnxEngine`) the hash runs beside the imports instead of
    waiting for the GIL between chunks."""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def check_sha256(digest: str, expected: str | None, what: str, path) -> None:
    """The one check of a file's sha256 (``digest``) against the registry's (``expected``; None:
    nothing to check), for weights files and ONNX graphs alike. Raises WeightsError."""
    if expected is not None and digest != expected.strip().lower():
        raise WeightsError(
            f"checksum mismatch for {what} '{path}'",
            hint=f"expected sha256 {expected[:12]}..., got {digest[:12]}...; the file is corrupt or was replaced",
        )


def tensors_sha256(state_dict: dict) -> str:
    """A sha256 over a state dict's tensors: for each key in sorted order its name, dtype, shape
    and raw bytes (CPU, contiguous). Equal for equal tensors, whatever file holds them."""
    h = hashlib.sha256()
    for key in sorted(state_dict):
        t = state_dict[key].detach().to("cpu").contiguous()
        h.update(f"{key}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        import torch

        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _few(keys) -> str:
    keys = sorted(keys)
    shown = ", ".join(keys[:_MAX_KEYS_SHOWN])
    more = len(keys) - _MAX_KEYS_SHOWN
    return shown + (f" (+{more} more)" if more > 0 else "")


# ----------------------------------------------------------------------------------------------
# weights files


def save_weights(path, model, config: dict, name: str, meta: dict | None = None) -> str:
    """Save a model as a weights file, atomically.

    Args:
        path: the file to write (its folder is created).
        model: the ``torch.nn.Module`` (its ``state_dict`` is saved; float tensors as float32).
        config: the ``build_model`` config it was built from (JSON-able).
        name: the model's name, e.g. ``"ihn-1s"``.
        meta: provenance, JSON-able (data, steps, pairs seen, batch, hardware, time, val MACE...).
    Returns:
        the sha256 hex of the written file.
    Raises:
        OutputError: the file cannot be written.
    """
    import torch

    state = {}
    for key, t in model.state_dict().items():
        t = t.detach().to("cpu")
        if t.is_floating_point():
            t = t.to(torch.float32)
        # contiguous + clone: each tensor owns exactly its bytes (no shared or oversized storage).
        state[str(key)] = t.contiguous().clone()
    blob = {
        "format": FORMAT,
        "version": VERSION,
        "name": str(name),
        "config": plain_json(config, "config"),
        "state_dict": state,
        "meta": plain_json(meta or {}, "meta"),
        "tensors_sha256": tensors_sha256(state),
    }
    buf = io.BytesIO()
    torch.save(blob, buf)
    data = buf.getvalue()
    write_bytes(Path(path), data)
    return hashlib.sha256(data).hexdigest()


def _read_blob(path: Path, expected_sha256: str | None):
    """Read, verify and unpickle (weights_only) a weights file. Returns ``(blob, sha256)``."""
    return read_torch_file(path, "weights file", expected_sha256=expected_sha256,
                           foreign_hint="only ihn-cli weights files are accepted",
                           corrupt=f"weights file '{path}' is corrupt or not an ihn-cli weights file")


def read_torch_file(path, what: str, *, expected_sha256: str | None = None, foreign_hint: str = "",
                    corrupt: str | None = None):
    """Read and unpickle a ``torch.save`` file safely (``weights_only=True``: never runs code).

    Args:
        path: the file; what: how messages name it (``"weights file"``, ``"checkpoint"``).
        expected_sha256: if given, the file's bytes must have this sha256 (checked first).
        foreign_hint, corrupt: the hint for a pickle of foreign objects, the message for junk.
    Returns:
        ``(obj, sha256)``: the unpickled object and the sha256 of the file's bytes.
    Raises:
        WeightsError: missing, a directory, unreadable, checksum mismatch, empty, corrupt or
        truncated bytes, or a pickle holding objects other than tensors and plain values.
    """
    import torch

    path = Path(path)
    corrupt = corrupt or f"{what} '{path}' is corrupt or truncated"
    from .weightfiles import read_weights_bytes

    data = read_weights_bytes(path, what)
    digest = hashlib.sha256(data).hexdigest()
    # Check the bytes before unpickling anything, and unpickle the very bytes that were checked.
    check_sha256(digest, expected_sha256, what, path)
    # Junk bytes fed to the weights-only unpickler mostly fail as "unsupported global", which
    # would read as a malicious pickle; only bytes that look like torch data get that far.
    if not _looks_like_torch(data):
        raise WeightsError(corrupt)
    try:
        with warnings.catch_warnings():
            # torch warns about unusual pickle protocols before refusing; the error says enough.
            warnings.simplefilter("ignore")
            obj = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # The weights-only unpickler fails alike on foreign objects and on damaged bytes; a
        # pickle that parses cleanly was refused for what it holds, anything else is corrupt.
        if _parses_as_pickle(data):
            raise WeightsError(
                f"refused to load {what} '{path}': it holds pickled objects other than tensors",
                hint=foreign_hint or None,
            ) from None
        raise WeightsError(corrupt) from None
    except Exception:  # torch raises RuntimeError, EOFError, ValueError, ... on bad bytes
        raise WeightsError(corrupt) from None
    return obj, digest


def _read_graph(path: Path, expected_sha256: str | None):
    """Read and verify an exported graph that carries its weights (:mod:`ihn_cli.graphweights`).
    Returns ``(blob, sha256)``, the blob shaped like a weights file's (its tensors flat)."""
    from .graphweights import TENSORS_KEY, read_graph_state
    from .weightfiles import read_weights_bytes

    data = read_weights_bytes(path, "ONNX graph")
    digest = hashlib.sha256(data).hexdigest()
    check_sha256(digest, expected_sha256, "ONNX graph", path)
    config, state, meta = read_graph_state(data, path)
    if not isinstance(config, dict):
        raise WeightsError(f"ONNX graph '{path}' has metadata whose ihn_config is not an object")
    blob = {"format": "ihn-cli-onnx", "name": meta.get("ihn_name") or path.stem, "config": config,
            "state_dict": state, "meta": {}, "tensors_sha256": meta.get(TENSORS_KEY)}
    if not isinstance(blob["tensors_sha256"], str):
        raise WeightsError(f"ONNX graph '{path}' has no {TENSORS_KEY} metadata")
    return blob, digest


def _looks_like_torch(data: bytes) -> bool:
    """Whether ``data`` starts like a ``torch.save`` file: a zip archive (the current format)
    or a pickle of protocol 2..5 (the legacy format, and plain pickles)."""
    return data[:4] == _ZIP_MAGIC or (len(data) >= 2 and data[0] == _PICKLE_PROTO and 2 <= data[1] <= 5)


def _parses_as_pickle(data: bytes) -> bool:
    """Whether the pickle in ``data`` (the whole stream, or a torch zip's ``data.pkl``) is
    well-formed. ``pickletools.genops`` only parses opcodes: nothing in the file is run."""
    if data[:4] == _ZIP_MAGIC:
        import zipfile  # only for .pt files (torch's zip format), not for the onnx engine's start

        try:
            with zipfile.ZipFile(io.BytesIO(data)) as z:
                infos = [i for i in z.infolist() if i.filename.rsplit("/", 1)[-1] == "data.pkl"]
                # torch stores members uncompressed: a bigger member is not ours (nor a zip bomb).
                if len(infos) != 1 or infos[0].file_size > len(data):
                    return False
                data = z.read(infos[0])  # checks the member's CRC
        except Exception:  # zipfile raises BadZipFile, zlib.error, EOFError, ... on bad bytes
            return False
    try:
        for _ in pickletools.genops(data):
            pass
    except Exception:  # ValueError for an unknown opcode or a stream without STOP, ...
        return False
    return True


def _check_blob(blob, path: Path) -> None:
    """Check the top-level structure of a loaded weights dict."""
    import torch

    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise WeightsError(f"'{path}' is not an ihn-cli weights file", hint=f"expected format '{FORMAT}'")
    version = blob.get("version")
    if version != VERSION:
        raise WeightsError(f"weights file '{path}' has format version {version!r}; this ihn-cli reads version {VERSION}")
    if not isinstance(blob.get("config"), dict):
        raise WeightsError(f"weights file '{path}' has no config")
    sd = blob.get("state_dict")
    if not isinstance(sd, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in sd.items()):
        raise WeightsError(f"weights file '{path}' has no valid state_dict")
    if not isinstance(blob.get("meta", {}), dict) or not isinstance(blob.get("name", ""), str):
        raise WeightsError(f"weights file '{path}' has a malformed name or meta")
    check_tensors(sd, blob.get("tensors_sha256"), f"weights file '{path}'")


def check_tensors(state_dict: dict, expected: str | None, where: str) -> None:
    """Compare :func:`tensors_sha256` of ``state_dict`` with the one its file recorded
    (None: the file has none, nothing to check). Raises WeightsError on a mismatch."""
    if expected is None:
        return
    if not isinstance(expected, str) or tensors_sha256(state_dict) != expected:
        raise WeightsError(f"{where} is corrupt: its tensors do not match their recorded checksum",
                           hint="the file was damaged after it was written; use an intact copy")


# Allowed values of the integer config keys (a file's config is data, not trusted to be sane:
# iters=0 or dim=10**9 would fail later, or allocate without bound).
_CONFIG_RANGES = {"dim": (8, 4096), "n1": (1, 4096), "n2": (1, 4096), "radius": (1, 16), "iters": (1, 1000),
                  "image_size": (32, 1024), "band2": (0, 64), "scales": (1, 2)}


def _check_config(config: dict, path: Path) -> None:
    for key, (lo, hi) in _CONFIG_RANGES.items():
        if key not in config:
            continue
        v = config[key]
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise WeightsError(f"weights file '{path}' has an invalid config: {key}={v!r} (expected an integer "
                               f"from {lo} to {hi})")
    if "mov" in config and not isinstance(config["mov"], bool):
        raise WeightsError(f"weights file '{path}' has an invalid config: mov={config['mov']!r} (expected true or false)")


def _build(config: dict, path: Path):
    """``build_model(config)``, with a config that is not one of ours turned into WeightsError."""
    from .model import PRESETS, build_model

    known = set().union(*(set(c) for c in PRESETS.values()))
    unknown = set(config) - known
    if unknown:
        raise WeightsError(f"weights file '{path}' has a config with unknown keys: {_few(unknown)}")
    _check_config(config, path)
    try:
        return build_model(dict(config))
    except Exception as e:  # a bad value in a file's config is the file's fault, not a crash
        raise WeightsError(f"weights file '{path}' has an invalid config: {e}") from None


def _check_state_dict(model, sd: dict, path: Path) -> None:
    """Compare keys and shapes first, so that a mismatch gives one clear message."""
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    have = {k: tuple(v.shape) for k, v in sd.items()}
    problems = []
    missing = set(want) - set(have)
    unexpected = set(have) - set(want)
    shapes = [k for k in set(want) & set(have) if want[k] != have[k]]
    if missing:
        problems.append(f"missing keys {_few(missing)}")
    if unexpected:
        problems.append(f"unexpected keys {_few(unexpected)}")
    if shapes:
        shapes.sort()
        shown = ", ".join(f"{k} {list(have[k])} vs {list(want[k])}" for k in shapes[:_MAX_KEYS_SHOWN])
        more = len(shapes) - _MAX_KEYS_SHOWN
        problems.append(f"wrong shapes (file vs model) {shown}" + (f" (+{more} more)" if more > 0 else ""))
    if problems:
        raise WeightsError(f"weights do not match the architecture: {'; '.join(problems)}", hint=f"file '{path}'")


def load_weights(path, *, expected_sha256: str | None = None, device="cpu"):
    """Load a weights file, or an exported graph that carries its weights (``.onnx``:
    :mod:`ihn_cli.graphweights`), into a freshly built model.

    Args:
        path: the weights file or graph.
        expected_sha256: if given, the file's sha256 must equal it (checked before parsing).
        device: where to put the model.
    Returns:
        ``(model, info)``: the model in eval mode on ``device``, and the file's dict without
        ``state_dict`` (``format, version, name, config, meta``) plus ``path`` (str) and ``sha256``.
    Raises:
        WeightsError: missing file, checksum mismatch, corrupt or foreign file, or weights that
        do not match the architecture their config describes.
    """
    path = Path(path)
    graph = path.suffix.lower() == ".onnx"
    blob, digest = (_read_graph if graph else _read_blob)(path, expected_sha256)
    if not graph:
        _check_blob(blob, path)
    from .model import LATER_KEYS

    config = {**LATER_KEYS, **blob["config"]}  # files written before a key existed
    blob["config"] = config
    model = _build(config, path)
    sd = blob["state_dict"]
    if graph:  # a graph's tensors come flat: the model's shapes, then the graph's checksum of them
        shapes = {k: v.shape for k, v in model.state_dict().items()}
        sd = {k: v.reshape(shapes[k]) if k in shapes and v.numel() == shapes[k].numel() else v for k, v in sd.items()}
    _check_state_dict(model, sd, path)
    if graph:
        check_tensors(sd, blob["tensors_sha256"], f"ONNX graph '{path}'")
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as e:  # e.g. a dtype the parameter cannot take
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise WeightsError(f"weights do not match the architecture: {first}", hint=f"file '{path}'") from None
    model.to(device).eval()
    info = {k: v for k, v in blob.items() if k != "state_dict"}
    info.setdefault("name", path.stem)
    info.setdefault("meta", {})
    info["path"] = str(path)
    info["sha256"] = digest
    return model, info


def load_named(name: str, device="cpu"):
    """Load a registered model's weights, verified against the registry's sha256.

    Returns ``(model, info)`` as :func:`load_weights`. Raises ModelError for an unknown or
    untrained name, WeightsError for a bad file (or a file whose config is not the registry's).
    """
    path, entry = resolve(name)
    model, info = load_weights(path, expected_sha256=entry.get("sha256"), device=device)
    reg_config = entry.get("config")
    if reg_config and reg_config != info["config"]:
        diff = sorted(k for k in set(reg_config) | set(info["config"]) if reg_config.get(k) != info["config"].get(k))
        raise WeightsError(
            f"weights file '{path}' does not have the registry's config for '{name}'",
            hint="differs in " + _few(diff),
        )
    return model, info
