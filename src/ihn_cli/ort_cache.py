"""onnxruntime InferenceSessions that optimise a graph once per machine and reuse the result.

Most of opening an InferenceSession is onnxruntime's graph optimisation (constant folding,
operator fusion, the convolutions' blocked NCHWc layout). Its result depends on the CPU (the NCHWc block is the
vector width) and on onnxruntime's version, so it cannot ship with the package. Instead the first
run on a machine saves its optimised graph in the cache folder, and later runs open that
file with optimisation off: the same graph, so the same answers (bit for bit, tested), at about a
third of the start-up.

The cache folder: ``$IHN_CACHE_DIR``; else ``$XDG_CACHE_HOME/ihn-cli``; else ``~/.cache/ihn-cli``.
``IHN_CACHE_DIR`` set empty turns the cache off. Next to each cached graph a record holds its
sha256 and its source's: a cached file used is always the one optimised from this source here (a
file copied over it, damaged or without its record is optimised again). A folder that cannot be
searched or written, a name too long for it, or a cached file that no longer opens, only costs
the optimisation again.

This module does not import torch; onnxruntime is imported by the caller.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
from pathlib import Path

__all__ = ["cache_dir", "cached_name", "open_session"]


def cache_dir() -> Path | None:
    """The folder for optimised graphs, or None where the cache is off (``IHN_CACHE_DIR=""``)."""
    env = os.environ.get("IHN_CACHE_DIR")
    if env is not None:
        return Path(env).expanduser() if env else None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ihn-cli"


def _machine_tag() -> str:
    """A short digest of what the optimised graph depends on here: the architecture and the CPU's
    feature flags (Linux), else the processor's name."""
    ident = platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("flags") or line.startswith("Features"):  # x86 / ARM
                    ident += " " + " ".join(sorted(line.partition(":")[2].split()))
                    break
    except OSError:
        ident += " " + platform.processor()
    return hashlib.sha256(ident.encode()).hexdigest()[:12]


def cached_name(source_sha256: str, ort_version: str) -> str:
    """The cached file's name for a graph (by its sha256) under this onnxruntime and CPU."""
    return f"{source_sha256[:32]}-ort{ort_version}-{_machine_tag()}.onnx"


def open_session(ort, path: Path, source_sha256: str, options, providers):
    """``(inference, how)``: an ``ort.InferenceSession`` of the graph at ``path`` (sha256
    ``source_sha256``) with ``options`` (whose graph optimisation level this sets), ``how`` one of
    ``cached`` (the optimised file was here), ``saved`` (optimised now and kept) or ``optimised``
    (optimised now, not kept: no cache). onnxruntime's exceptions propagate."""
    folder = cache_dir()
    target = None if folder is None else folder / cached_name(source_sha256, ort.__version__)
    cached = None if target is None else _read_cached(target, source_sha256)
    if cached is not None:
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        try:
            return ort.InferenceSession(cached, options, providers=providers), "cached"
        except Exception:  # a damaged cached file: optimise the source again below
            _forget(target)
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    tmp = None
    if target is not None:
        with contextlib.suppress(OSError):
            folder.mkdir(parents=True, exist_ok=True)
            import tempfile  # only when a graph is saved

            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
            os.close(fd)
            options.optimized_model_filepath = tmp
            # onnxruntime warns that a graph saved with the NCHWc layout is specific to this machine:
            # which is what the file name says.
            options.log_severity_level = 3
    try:
        inference = ort.InferenceSession(str(path), options, providers=providers)
    except Exception:
        if tmp is None:
            raise
        # Perhaps only the optimised copy could not be written (a full disk): once more without it.
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        options.optimized_model_filepath = ""
        return ort.InferenceSession(str(path), options, providers=providers), "optimised"
    except BaseException:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        raise
    if tmp is None:
        return inference, "optimised"
    try:
        with open(tmp, "rb") as f:
            digest = hashlib.sha256(f.read()).hexdigest()
        if os.path.getsize(tmp) == 0:
            raise OSError("onnxruntime wrote no optimised graph")
        _write_record(target, f"{digest} {source_sha256}\n")
        os.replace(tmp, target)
        return inference, "saved"
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        return inference, "optimised"


def _record(target: Path) -> Path:
    """The record next to a cached graph: ``<sha256 of the cached file> <sha256 of its source>``."""
    return target.with_name(target.name + ".sha256")


def _read_cached(target: Path, source_sha256: str) -> bytes | None:
    """The cached graph's bytes when its record vouches for them (the very bytes, optimised from
    this source), else None: a cache folder that cannot be searched or read, a file missing,
    replaced (another model's graph copied over it) or damaged; the last two are removed."""
    try:
        if not target.is_file():
            return None
        want = _record(target).read_text(encoding="ascii").split()
        data = target.read_bytes()
    except (OSError, ValueError):  # unreadable (permissions, a name too long), no record, not ASCII
        return None
    if want != [hashlib.sha256(data).hexdigest(), source_sha256]:
        _forget(target)
        return None
    return data


def _forget(target: Path) -> None:
    for p in (target, _record(target)):
        with contextlib.suppress(OSError):
            p.unlink()


def _write_record(target: Path, text: str) -> None:
    import tempfile

    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(text)
        os.replace(tmp, _record(target))
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
