"""The model registry: ``registry.json`` in the weights folder names each model's files, their
sha256, config, provenance and accuracy. Nothing here imports torch."""

from __future__ import annotations

import json
import os
from pathlib import Path

from .atomic import write_bytes
from .errors import ModelError, WeightsError

__all__ = ["REGISTRY_NAME", "weights_dir", "registry_path", "read_registry", "list_models", "resolve", "register",
           "resolve_onnx", "resolve_graph", "register_onnx", "plain_json"]

REGISTRY_NAME = "registry.json"


def plain_json(value, what: str):
    """``value`` as plain JSON values (dicts, lists, str, numbers, bool, None)."""
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as e:
        raise TypeError(f"{what} must be JSON-able: {e}") from None


def weights_dir() -> Path:
    """The weights folder: ``$IHN_WEIGHTS_DIR`` if set; else the copy a wheel installs as
    package data (``ihn_cli/_weights``); else the repository's ``weights/`` (a source checkout
    or an editable install: ``src/ihn_cli/../../weights``)."""
    env = os.environ.get("IHN_WEIGHTS_DIR")
    if env:
        return Path(env).expanduser()
    # The packaged copy first: from an installed wheel, the folder two levels up from this file
    # is no repository, and may hold an unrelated "weights" folder.
    packaged = Path(__file__).resolve().parent / "_weights"
    if packaged.is_dir():
        return packaged
    return Path(__file__).resolve().parent.parent.parent / "weights"


def registry_path() -> Path:
    """``<weights folder>/registry.json``."""
    return weights_dir() / REGISTRY_NAME


def read_registry() -> dict:
    """The whole registry dict ``{"models": {name: entry}}``.

    Raises WeightsError when the registry is missing or is not valid JSON of that shape.
    """
    path = registry_path()
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise WeightsError(
            f"model registry '{path}' not found", hint="set IHN_WEIGHTS_DIR to a folder with registry.json"
        ) from None
    except OSError as e:
        raise WeightsError(f"cannot read model registry '{path}': {e.strerror or e}") from None
    try:
        reg = json.loads(text)
    except ValueError as e:
        raise WeightsError(f"model registry '{path}' is not valid JSON: {e}") from None
    if not isinstance(reg, dict) or not isinstance(reg.get("models"), dict):
        raise WeightsError(f"model registry '{path}' has no \"models\" object")
    for name, entry in reg["models"].items():
        if not isinstance(entry, dict):
            raise WeightsError(f"model registry '{path}': entry '{name}' is not an object")
        onnx = entry.get("onnx")
        if onnx is not None and not isinstance(onnx, dict):
            raise WeightsError(f"model registry '{path}': entry '{name}': \"onnx\" is not an object")
        for where, obj in ((name, entry), (f"{name}.onnx", onnx or {})):
            for key in ("file", "sha256", "source_sha256"):
                if obj.get(key) is not None and not isinstance(obj[key], str):
                    raise WeightsError(f"model registry '{path}': entry '{where}': \"{key}\" is not a string")
    return reg


def list_models() -> dict:
    """``{name: entry}`` for every model in the registry, in registry order."""
    return dict(read_registry()["models"])


def resolve(name: str):
    """The weights file of a registered model.

    Returns:
        ``(path, entry)``: the absolute ``Path`` of its weights file and its registry entry.
    Raises:
        ModelError: the name is unknown, or the model has no trained weights yet.
    """
    models = list_models()
    if name not in models:
        raise ModelError(f"unknown model '{name}'", hint="known: " + ", ".join(models))
    entry = models[name]
    if not entry.get("file"):
        trained = [n for n, e in models.items() if e.get("file")]
        hint = "train it with `ihn train`, or pass --weights FILE"
        if trained:
            hint += "; trained: " + ", ".join(trained)
        raise ModelError(f"no trained weights for '{name}' yet", hint=hint)
    path = Path(entry["file"])
    if not path.is_absolute():
        path = weights_dir() / path
    return path, entry


def register(
    name: str,
    *,
    file: str | None,
    sha256: str | None,
    config: dict,
    provenance: dict | None = None,
    accuracy: dict | None = None,
    description: str | None = None,
) -> dict:
    """Add or update one registry entry (the registry file is rewritten atomically).

    ``file`` is relative to the weights folder. Fields left ``None`` keep their old value
    (``file`` and ``sha256`` are always set as given). Returns the new entry.
    """
    path = registry_path()
    try:
        reg = read_registry()
    except WeightsError:
        if path.exists():
            raise
        reg = {"models": {}}
    entry = dict(reg["models"].get(name, {}))
    entry["file"] = file
    entry["sha256"] = sha256
    entry["config"] = plain_json(config, "config")
    for key, value in (("provenance", provenance), ("accuracy", accuracy), ("description", description)):
        if value is not None:
            entry[key] = plain_json(value, key)
        entry.setdefault(key, {} if key != "description" else "")
    reg["models"][name] = entry
    write_bytes(path, (json.dumps(reg, indent=2) + "\n").encode("utf-8"))
    return entry


def resolve_onnx(name: str):
    """The exported ONNX graph of a registered model (see :mod:`ihn_cli.export`), or None.

    The registry entry's ``onnx`` object names it: ``{"file", "sha256", "source_sha256", "iters"}``,
    ``source_sha256`` being the sha256 of the weights file it was exported from. A graph whose
    ``source_sha256`` is not the entry's current ``sha256`` is stale and not used (None).

    Returns:
        ``(path, onnx_entry)`` with the absolute ``Path``, or None where there is no usable graph.
    Raises:
        ModelError: the name is unknown.
    """
    return resolve_graph(name, "onnx")


def resolve_graph(name: str, key: str):
    """``(path, graph entry)`` of the graph a registered model's entry names under ``key``
    (``onnx``, or ``onnx_int8``: :mod:`ihn_cli.quantize`), or None where there is none, its file is
    missing, or it was made from other weights than the entry's (stale). ModelError for an
    unknown name."""
    models = list_models()
    if name not in models:
        raise ModelError(f"unknown model '{name}'", hint="known: " + ", ".join(models))
    entry = models[name]
    graph = entry.get(key)
    if not isinstance(graph, dict) or not graph.get("file") or graph.get("source_sha256") != entry.get("sha256"):
        return None
    path = Path(graph["file"])
    if not path.is_absolute():
        path = weights_dir() / path
    return (path, dict(graph)) if path.is_file() else None


def register_onnx(name: str, *, file: str, sha256: str, source_sha256: str, iters: int) -> dict:
    """Record a registered model's exported graph (``file`` relative to the weights folder) in its
    entry's ``onnx`` object; the registry file is rewritten atomically. Returns the entry."""
    path = registry_path()
    reg = read_registry()
    if name not in reg["models"]:
        raise ModelError(f"unknown model '{name}'")
    entry = reg["models"][name]
    entry["onnx"] = {"file": file, "sha256": sha256, "source_sha256": source_sha256, "iters": int(iters)}
    write_bytes(path, (json.dumps(reg, indent=2) + "\n").encode("utf-8"))
    return entry
