"""``ihn train``: train IHN on a folder of photos (synthetic homographies, the paper's protocol)."""

from __future__ import annotations

import logging
import os
import sys

import click

from ._command import Command, Option
from ._options import DEVICE, precision_option, threads_option
from ..limits import MAX_TRAIN_ITERS


class FiniteFloat(click.ParamType):
    """A float option that must be finite (never nan or inf) and within ``lo`` .. ``hi``;
    ``lo_open``: ``lo`` itself excluded."""

    name = "float"

    def __init__(self, lo: float | None = None, hi: float | None = None, lo_open: bool = False):
        self.lo, self.hi, self.lo_open = lo, hi, lo_open

    def convert(self, value, param, ctx):
        import math

        if isinstance(value, float):
            v = value
        else:
            try:
                v = float(value)
            except (TypeError, ValueError):
                self.fail(f"'{value}' is not a number", param, ctx)
        if not math.isfinite(v):
            self.fail(f"{value} is not a finite number", param, ctx)
        low_bad = self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo)
        if low_bad or (self.hi is not None and v > self.hi):
            self.fail(f"{value} is not in {self._range()}", param, ctx)
        return v

    def _range(self) -> str:
        lo = "" if self.lo is None else f"{self.lo:g}"
        hi = "" if self.hi is None else f"{self.hi:g}"
        if self.hi is None:
            return f"the range x{'>' if self.lo_open else '>='}{lo}"
        return f"the range {lo}{'<' if self.lo_open else '<='}x<={hi}"



@click.command("train", cls=Command, sections={
    "Augmentation": ("rho", "photometric", "blur", "noise", "moving_objects"),
    "Advanced": ("lr", "weight_decay", "alpha", "iters", "scale2_jitter", "freeze", "seed", "precision", "threads",
                 "ckpt_every", "val_every", "log_every", "val_per_image", "arch", "export_only"),
})
@click.argument("data", required=False, type=click.Path(file_okay=False))
@click.option("--pair-dirs", "--pairs", "pairs", cls=Option, former=("--pairs",), nargs=2,
              type=click.Path(file_okay=False), default=None, metavar="DIR_A DIR_B",
              help="Instead of DATA: pixel-aligned pairs of two modalities with the same file names (source "
                   "from A, target from B).")
@click.option("--val", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Held-out folder for validation MACE.")
@click.option("--model", "-m", default="ihn-1s", show_default=True, metavar="NAME", help="Architecture preset to train.")
@click.option("--steps", type=click.IntRange(1), default=120_000, show_default=True, metavar="N", help="Optimiser steps.")
@click.option("--batch-size", "batch", type=click.IntRange(1), default=16, show_default=True, metavar="B",
              help="Pairs per optimiser step.")
@click.option("--lr", type=FiniteFloat(0, lo_open=True), default=2.5e-4, show_default=True,
              help="Maximum learning rate (one-cycle).")
@click.option("--weight-decay", type=FiniteFloat(0), default=1e-5, show_default=True)
@click.option("--alpha", type=FiniteFloat(0, 1), default=0.85, show_default=True,
              help="Loss weight decay over iterations (0..1).")
@click.option("--iters", "-k", type=click.IntRange(1, MAX_TRAIN_ITERS), default=6, show_default=True, metavar="K",
              help="Iterations per scale.")
@click.option("--rho", type=click.FloatRange(1, 64), default=32.0, show_default=True, metavar="PX",
              help="Maximum corner shift of the synthetic pairs, px.")
@click.option("--photometric/--no-photometric", default=False, help="Independent illumination changes per side.")
@click.option("--blur", type=click.FloatRange(0, 1), default=0.0, metavar="P", help="Probability of blurring each side.")
@click.option("--noise", type=click.FloatRange(0, 1), default=0.0, metavar="P",
              help="Probability of adding noise to each side.")
@click.option("--moving-objects", is_flag=True, help="Paste foreign patches onto the source (for ihn-mov).")
@click.option("--scale2-jitter", type=click.FloatRange(0, 32), default=0.0, show_default=True, metavar="PX",
              help="2 scales: move the corners of the scale-1 estimate that scale 2 starts from by up to PX "
                   "(training only; gives a warm-started scale 2 residuals to learn from).")
@click.option("--freeze", multiple=True, metavar="PREFIX",
              help="Keep the parameters whose names start with PREFIX fixed (repeatable), e.g. est1. "
                   "encoder.unit2. encoder.proj_q. (what only the 1/4 scale uses); 'scale1' = those and "
                   "the shared stem and first unit.")
@click.option("--seed", type=int, default=0, show_default=True, metavar="S")
@precision_option
@click.option("--device", type=DEVICE, default="cpu", show_default=True, callback=lambda ctx, p, v: _auto_device(v),
              help="Where to train: cpu, cuda, cuda:N = the N-th GPU, or auto = cuda when available.")
@threads_option
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Run folder for checkpoint, log and history [default: runs/MODEL].")
@click.option("--ckpt-every", type=click.IntRange(1), default=200, show_default=True, metavar="N")
@click.option("--val-every", type=click.IntRange(1), default=500, show_default=True, metavar="N")
@click.option("--log-every", type=click.IntRange(1), default=20, show_default=True, metavar="N")
@click.option("--val-per-image", type=click.IntRange(1), default=10, show_default=True, metavar="N")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its checkpoint.")
@click.option("--init-weights", "--init", "init", cls=Option, former=("--init",), type=click.Path(dir_okay=False),
              default=None, metavar="FILE",
              help="Start from the parameters of this weights file that fit the preset (e.g. ihn-1s's for ihn-2s).")
@click.option("--export", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="Write registry-format weights here at the end [default: OUT/MODEL.pt].")
@click.option("--arch", multiple=True, metavar="KEY=VALUE",
              help="Override an architecture value of the preset, e.g. --arch n1=64 (repeatable).")
@click.option("--export-only", is_flag=True, help="Export the checkpoint in --out without training.")
def train(data, pairs, val, model, steps, batch, lr, weight_decay, alpha, iters, rho, photometric, blur, noise,
          moving_objects, scale2_jitter, freeze, seed, precision, device, threads, out_dir, ckpt_every, val_every, log_every, val_per_image, resume,
          init, export, arch, export_only):
    """Train IHN on the images in DATA (any size, any format) with synthetic homographies.

    Checkpoints are written atomically every --ckpt-every steps and on Ctrl-C / SIGTERM;
    --resume continues exactly where the run stopped.

    \b
      ihn train photos/train --val photos/val --model ihn-1s --out runs/ihn-1s
      ihn train photos/train --model ihn-2s --init-weights runs/ihn-1s/ihn-1s.pt
    """
    from ..errors import InputError

    _check_device(device)
    _check_distributed_env()
    if pairs:
        if data:
            raise click.UsageError("give either DATA or --pair-dirs DIR_A DIR_B, not both")
        data, pairs_b = pairs
    else:
        if not data:
            raise click.UsageError("missing DATA (a folder of images) or --pair-dirs DIR_A DIR_B")
        pairs_b = None
    for d in filter(None, (data, pairs_b, val)):
        if not os.path.isdir(d):
            raise InputError(f"not a directory: '{d}'")
    out_dir = out_dir or os.path.join("runs", model)
    if precision == "int8":  # the one --precision of every command; int8 is for graphs (ihn export)
        raise click.UsageError("--precision int8: training runs in fp32 or bf16 (int8 graphs: ihn export)")
    if (resume or export_only) and not os.path.isdir(out_dir):
        from ..errors import WeightsError

        raise WeightsError(f"no checkpoint to resume: '{out_dir}' does not exist",
                           hint="check --out, or start a new run without --resume")
    main_rank = os.environ.get("RANK", "0") == "0"  # under torchrun only rank 0 logs and writes
    with _run_folder(out_dir, main_rank):
        _train(data, pairs_b, val, model, steps, batch, lr, weight_decay, alpha, iters, rho, photometric, blur,
               noise, moving_objects, scale2_jitter, freeze, seed, precision, device, threads, out_dir, ckpt_every,
               val_every, log_every, val_per_image, resume, init, export, arch, export_only, main_rank)


def _train(data, pairs_b, val, model, steps, batch, lr, weight_decay, alpha, iters, rho, photometric, blur, noise,
           moving_objects, scale2_jitter, freeze, seed, precision, device, threads, out_dir, ckpt_every, val_every,
           log_every, val_per_image, resume, init, export, arch, export_only, main_rank):
    from ..train import TrainConfig, Trainer

    cfg = TrainConfig(
        data=data, pairs_b=pairs_b, model=model, val=val, steps=steps, batch=batch, lr=lr,
        weight_decay=weight_decay, alpha=alpha, iters=iters, rho=rho, photometric=photometric, blur=blur,
        noise=noise, moving_objects=moving_objects, scale2_jitter=scale2_jitter, freeze=list(freeze), seed=seed, precision=precision, device=device,
        threads=threads or 0, out_dir=out_dir, ckpt_every=ckpt_every, val_every=val_every, log_every=log_every,
        val_per_image=val_per_image, init=init, export=export, arch=_parse_arch(arch),
    )
    export = export or os.path.join(out_dir, f"{model}.pt")
    _check_export(export)  # before hours of training, not after
    trainer = Trainer(cfg, resume=resume or export_only)
    if not export_only:
        if main_rank:
            with _progress(trainer) as update:
                result = trainer.run(progress=update)
        else:
            result = trainer.run()
        if result["stopped"]:
            click.echo(f"stopped at step {trainer.step}; checkpoint in {trainer.ckpt_path} (resume with --resume)",
                       err=True)
            sys.exit(130)
    sha = trainer.export(export)
    if sha:
        click.echo(f"wrote {export} (sha256 {sha}) after {trainer.step} steps", err=True)


def _auto_device(device: str) -> str:
    """``--device auto``: cuda when torch sees a GPU, else cpu; any other value as it is."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _check_export(path: str) -> None:
    """OutputError unless the weights file could be written: its folder, or the nearest folder
    above it that exists (``save_weights`` creates the missing ones), takes a new file."""
    from pathlib import Path

    from ..atomic import check_writable

    p = Path(os.path.abspath(path))
    parent = p.parent
    while not os.path.lexists(parent) and parent != parent.parent:
        parent = parent.parent
    check_writable(parent / p.name)


def _parse_arch(items) -> dict:
    from ..model import CONFIG_KEYS
    from ..weights import _CONFIG_RANGES  # the values a weights file may hold: what training may make

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in CONFIG_KEYS - {"scales", "mov", "iters"}:
            raise click.BadParameter(f"'{item}': expected KEY=VALUE with KEY one of dim, n1, n2, radius, image_size",
                                     param_hint="--arch")
        try:
            out[key] = int(value)
        except ValueError:
            raise click.BadParameter(f"'{item}': {key} must be an integer", param_hint="--arch") from None
        lo, hi = _CONFIG_RANGES.get(key, (None, None))
        if lo is not None and not lo <= out[key] <= hi:
            raise click.BadParameter(f"'{item}': {key} must be from {lo} to {hi}", param_hint="--arch")
    return out


def _check_device(device: str) -> None:
    """A usage error unless ``--device`` is cpu, or cuda / cuda:N with that GPU here."""
    import re

    m = re.fullmatch(r"cpu|cuda(?::(\d+))?", device)
    if m is None:
        raise click.BadParameter(f"'{device}': expected cpu, cuda or cuda:N", param_hint="--device")
    if device.startswith("cuda"):
        import torch

        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        index = int(m.group(1) or 0)
        if index >= count:
            raise click.BadParameter(f"'{device}': this machine has {count or 'no'} CUDA device(s)"
                                     + ("" if count else " (or torch was built without CUDA)"), param_hint="--device")


def _check_distributed_env() -> None:
    """A usage error when torchrun's variables (WORLD_SIZE, RANK, LOCAL_RANK) are set but not
    numbers that fit together."""
    values = {}
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        text = os.environ.get(name)
        if text is None:
            continue
        try:
            values[name] = int(text)
        except ValueError:
            raise click.UsageError(f"the environment variable {name}={text!r} is not an integer "
                                   "(set by torchrun; unset it to train in one process)") from None
    world, rank = values.get("WORLD_SIZE", 1), values.get("RANK", 0)
    if world < 1 or not 0 <= rank < world:
        raise click.UsageError(f"the environment has WORLD_SIZE={world} and RANK={rank}: expected "
                               "0 <= RANK < WORLD_SIZE (set by torchrun; unset them to train in one process)")


class _run_folder:
    """The run folder for the duration of ``ihn train``: created if needed, ``train.log`` (every
    record) in it, and warnings (skipped files, ...) on stderr too. When the command fails before a
    checkpoint exists (bad data, bad options), what it created is removed again: no ``train.log``
    and no folder of a run that never started."""

    def __init__(self, out_dir: str, main_rank: bool):
        self.out_dir, self.main_rank = out_dir, main_rank
        self.log_path = os.path.join(out_dir, "train.log")
        self.handlers = []

    def __enter__(self):
        from ..errors import OutputError, one_line, shown

        self.created_dir = not os.path.isdir(self.out_dir)
        try:
            os.makedirs(self.out_dir, exist_ok=True)
        except (OSError, ValueError) as e:
            why = "permission denied" if isinstance(e, PermissionError) else getattr(e, "strerror", None) or one_line(e)
            raise OutputError(f"cannot write the run folder {shown(self.out_dir)}: {why}") from None
        self.had_log = os.path.exists(self.log_path)
        log = logging.getLogger("ihn_cli")
        log.setLevel(logging.INFO)
        if self.main_rank:
            try:
                fh = logging.FileHandler(self.log_path)
            except OSError as e:
                if self.created_dir:
                    os.rmdir(self.out_dir)
                why = "permission denied" if isinstance(e, PermissionError) else e.strerror or one_line(e)
                raise OutputError(f"cannot write {shown(self.log_path)}: {why}") from None
            fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
            err = logging.StreamHandler(sys.stderr)
            err.setLevel(logging.WARNING)
            err.setFormatter(logging.Formatter("Warning: %(message)s"))
            self.handlers = [fh, err]
            for h in self.handlers:
                log.addHandler(h)
        return self

    def __exit__(self, kind, exc, tb):
        log = logging.getLogger("ihn_cli")
        for h in self.handlers:
            log.removeHandler(h)
            h.close()
        failed = kind is not None and not (issubclass(kind, SystemExit) and exc.code in (0, None, 130))
        if failed and not os.path.exists(os.path.join(self.out_dir, "checkpoint.pt")):
            if not self.had_log and os.path.exists(self.log_path):
                os.unlink(self.log_path)
            if self.created_dir:
                try:
                    os.rmdir(self.out_dir)  # only when empty
                except OSError:
                    pass
        return False


class _progress:
    """A rich progress bar on stderr: loss, running MACE, last validation MACE, pairs/s and ETA."""

    def __init__(self, trainer):
        self.trainer = trainer

    def __enter__(self):
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        self.p = Progress(
            TextColumn("[bold]train[/] {task.completed}/{task.total}"), BarColumn(),
            TextColumn("loss {task.fields[loss]}  mace {task.fields[mace]}  val {task.fields[val]}  "
                       "{task.fields[rate]} pairs/s"),
            TimeRemainingColumn(), console=Console(stderr=True), transient=False,
        )
        self.p.__enter__()
        t = self.trainer
        self.task = self.p.add_task("train", total=t.cfg.steps, completed=t.step, loss="-", mace="-", val="-", rate="-")
        return self.update

    def update(self, step, loss, mace, history):
        vals = [h["val_mace"] for h in history if "val_mace" in h]
        rates = [h["pairs_per_s"] for h in history if "pairs_per_s" in h]
        self.p.update(self.task, completed=step, loss=f"{loss:.3f}", mace=f"{mace:.2f}",
                      val=f"{vals[-1]:.3f}" if vals else "-", rate=f"{rates[-1]:.1f}" if rates else "-")

    def __exit__(self, *exc):
        self.p.__exit__(*exc)
