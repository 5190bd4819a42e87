"""Training checkpoints: written atomically, read safely (``weights_only``), checked.

A checkpoint is a ``torch.save`` dict: ``format`` (:data:`CKPT_FORMAT`), ``model`` (the state
dict) and its ``model_sha256``, ``opt``, ``sched``, ``step``, ``torch_rng``, and the run's
``config``, ``train_config``, ``history`` and ``elapsed`` seconds.
"""

from __future__ import annotations

import os

import torch

__all__ = ["CKPT_FORMAT", "save_checkpoint_file", "remove_stale_temps", "load_checkpoint", "all_finite", "load_step"]

CKPT_FORMAT = "ihn-cli-checkpoint"


def save_checkpoint_file(obj, path: str) -> None:
    """``torch.save(obj)`` to ``path`` through :func:`~ihn_cli.atomic.atomic_write`."""
    from .atomic import atomic_write

    with atomic_write(path, "wb") as f:
        torch.save(obj, f)


def remove_stale_temps(ckpt_path: str) -> list[str]:
    """Remove what interrupted checkpoint writes left next to ``ckpt_path``: ``atomic_write``'s
    ``.checkpoint.pt.XXXXXXXX.tmp`` and the ``checkpoint.pt.<pid>.tmp`` of older runs. Returns them."""
    from .atomic import remove_stale_temps as remove_atomic_temps

    removed = remove_atomic_temps(ckpt_path)
    folder, name = os.path.split(ckpt_path)
    for n in os.listdir(folder or "."):
        pid = n[len(name) + 1:-len(".tmp")] if n.startswith(name + ".") and n.endswith(".tmp") else ""
        if pid.isdigit():
            try:
                os.unlink(os.path.join(folder, n))
                removed.append(os.path.join(folder, n))
            except OSError:
                pass
    removed += remove_atomic_temps(os.path.join(folder, "history.json"))
    return removed


# What a checkpoint holds, and the type of each entry.
_CKPT_FIELDS = {"model": dict, "opt": dict, "sched": dict, "step": int, "torch_rng": torch.Tensor}


def load_checkpoint(path: str) -> dict:
    """Read a training checkpoint (``weights_only``: never runs code from the file).

    Raises:
        WeightsError: missing, empty, truncated, corrupt, foreign or malicious, not a checkpoint,
        or model tensors that do not match their recorded checksum.
    """
    from .errors import WeightsError
    from .weights import check_tensors, read_torch_file

    ck, _ = read_torch_file(path, "checkpoint", foreign_hint="only ihn-cli training checkpoints are accepted")
    if not isinstance(ck, dict) or ck.get("format") != CKPT_FORMAT:
        raise WeightsError(f"'{path}' is not an ihn-cli training checkpoint")
    for key, kind in _CKPT_FIELDS.items():
        if not isinstance(ck.get(key), kind) or isinstance(ck.get(key), bool):
            raise WeightsError(f"checkpoint '{path}' is malformed: no valid \"{key}\"")
    if not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in ck["model"].items()):
        raise WeightsError(f"checkpoint '{path}' is malformed: its model state is not tensors")
    check_tensors(ck["model"], ck.get("model_sha256"), f"checkpoint '{path}'")
    return ck


def all_finite(state: dict) -> bool:
    """Whether every floating-point tensor of a state dict is finite (no NaN, no inf)."""
    return all(bool(torch.isfinite(v).all()) for v in state.values() if v.is_floating_point())


def load_step(path: str) -> int | None:
    """The step of the checkpoint at ``path``, or None where there is none that loads."""
    from .errors import WeightsError

    if not os.path.exists(path):
        return None
    try:
        return int(load_checkpoint(path)["step"])
    except WeightsError:
        return None
