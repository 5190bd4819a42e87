"""Training loop: the paper's loss and optimiser, atomic checkpoints, exact resume, export.

The loss is ``sum_k alpha^(K-k-1) |D^{k+1} - D_gt|_1`` per scale, summed over scales (paper Eq. 6);
AdamW with a one-cycle schedule. A batch is a pure function of ``(seed, step)`` (see ``data``), so a
run that resumes from a checkpoint (model, optimiser, scheduler, step, RNG) continues exactly as an
uninterrupted run would.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import signal
import time
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
import torch

from . import data as D
from .checkpoint import CKPT_FORMAT, all_finite, load_checkpoint, load_step, remove_stale_temps, save_checkpoint_file
from .model import PRESETS, build_model
from .precision import choose as choose_precision

log = logging.getLogger("ihn_cli")



@dataclass
class TrainConfig:
    data: str
    model: str = "ihn-1s"
    val: str | None = None
    pairs_b: str | None = None  # second modality folder for --pairs DIR_A DIR_B
    steps: int = 120_000
    batch: int = 16
    lr: float = 2.5e-4
    weight_decay: float = 1e-5
    pct_start: float = 0.05
    alpha: float = 0.85
    iters: int = 6
    rho: float = 32.0
    photometric: bool = False
    blur: float = 0.0
    noise: float = 0.0
    moving_objects: bool = False
    scale2_jitter: float = 0.0  # px; 2 scales: perturb the scale-1 estimate scale 2 starts from (IHN.forward)
    freeze: list = field(default_factory=list)  # parameter-name prefixes (or "scale1") kept fixed
    seed: int = 0
    precision: str = "auto"  # auto | bf16 | fp32 (auto: bf16 where the device computes it natively)
    device: str = "cpu"
    threads: int = 0  # 0: torch's default
    out_dir: str = "runs/ihn-1s"
    ckpt_every: int = 200
    val_every: int = 500
    val_per_image: int = 10
    log_every: int = 20
    init: str | None = None  # weights file to start from (e.g. ihn-1s for ihn-2s)
    export: str | None = None  # weights file written at the end
    arch: dict = field(default_factory=dict)  # overrides of the preset (e.g. a tiny model for tests)


# What ``--freeze scale1`` stands for: everything the 1/4-scale estimate depends on. Frozen, a
# warm-started 2-scale model keeps its scale-1 answer exactly and only the 1/2 scale learns.
SCALE1_PREFIXES = ("encoder.stem.", "encoder.unit1.", "encoder.unit2.", "encoder.proj_q.", "est1.")


def freeze_parameters(model: torch.nn.Module, prefixes) -> int:
    """Stop gradients for the parameters whose names start with one of ``prefixes``; returns how many.

    ``"scale1"`` expands to :data:`SCALE1_PREFIXES`. A prefix that matches nothing is an error
    (a typo would otherwise train everything silently).
    """
    from .errors import ModelError

    expanded = []
    for p in prefixes:
        expanded.extend(SCALE1_PREFIXES if p == "scale1" else [p])
    names = [n for n, _ in model.named_parameters()]
    for p in expanded:
        if not any(n.startswith(p) for n in names):
            raise ModelError(f"--freeze '{p}' matches no parameter of this model",
                             hint="use 'scale1' or a prefix such as 'encoder.' or 'est1.'")
    count = 0
    for n, param in model.named_parameters():
        if any(n.startswith(p) for p in expanded):
            param.requires_grad_(False)
            count += 1
    return count


def sequence_loss(disps, gt, scale_iters, alpha: float) -> torch.Tensor:
    """Paper Eq. 6: ``disps`` every iteration's ``(B, 4, 2)``; ``scale_iters`` how many per scale."""
    loss, start = 0.0, 0
    for k_total in scale_iters:
        for k in range(k_total):
            w = alpha ** (k_total - k - 1)
            loss = loss + w * (disps[start + k] - gt).abs().mean()
        start += k_total
    return loss


def mace(disp: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of the average corner error: ``(B, 4, 2)`` x2 -> scalar."""
    return (disp.float() - gt.float()).norm(dim=-1).mean()


def _autocast(cfg: TrainConfig):
    dev = "cuda" if cfg.device.startswith("cuda") else "cpu"
    return torch.autocast(device_type=dev, dtype=torch.bfloat16, enabled=cfg.precision == "bf16")


def evaluate(model, src, tgt, gt, *, iters: int, batch: int = 32, precision: str = "fp32", device="cpu") -> np.ndarray:
    """Average corner error of each pair (numpy ``(N,)``), in the model's frame."""
    model.eval()
    errs = []
    dev = torch.device(device)
    with torch.inference_mode(), torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
        for i in range(0, len(src), batch):
            s = torch.from_numpy(src[i : i + batch]).to(dev)
            t = torch.from_numpy(tgt[i : i + batch]).to(dev)
            d = model(s, t, iters=iters)["disp"].float().cpu()
            errs.append((d - torch.from_numpy(gt[i : i + batch])).norm(dim=-1).mean(dim=-1).numpy())
    return np.concatenate(errs)


def _join_process_group(backend: str, world: int) -> None:
    """``torch.distributed.init_process_group(backend)`` on a thread, waited for here: Ctrl-C and
    SIGTERM stay honoured while the rendezvous blocks (its C++ wait would hold them), and after
    :data:`~ihn_cli.limits.RENDEZVOUS_TIMEOUT_S` without the other processes the run stops with an
    error instead of waiting for ever. Raises IHNError on a timeout, or what the join raised."""
    import threading

    from . import limits
    from .errors import IHNError

    outcome = {}

    def join():
        try:
            torch.distributed.init_process_group(backend)
            outcome["ok"] = True
        except Exception as e:  # reported from the main thread
            outcome["error"] = e

    t = threading.Thread(target=join, name="ihn-rendezvous", daemon=True)
    t.start()
    deadline = time.monotonic() + limits.RENDEZVOUS_TIMEOUT_S
    while t.is_alive() and time.monotonic() < deadline:
        t.join(0.2)
    if "error" in outcome:
        raise outcome["error"]
    if "ok" not in outcome:
        raise IHNError(f"the other {world - 1} process(es) of a distributed run (WORLD_SIZE={world}) did not "
                         f"meet within {limits.RENDEZVOUS_TIMEOUT_S} s",
                         hint="launch it with torchrun, or unset WORLD_SIZE, RANK and MASTER_ADDR to train in one process")


def hardware() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), cpu)
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}"


class Trainer:
    """Owns the model, optimiser, schedule and data of one run. ``run()`` trains to ``cfg.steps``."""

    def __init__(self, cfg: TrainConfig, resume: bool = False):
        self.cfg = cfg
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        # OpenCV's own thread pool fights torch's for the same cores: a batch of 8 pairs took
        # 113 ms with it and 1.9 ms without, next to a running training step.
        cv2.setNumThreads(1)
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        if self.world > 1 and cfg.device.startswith("cuda"):
            cfg.device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        self.device = torch.device(cfg.device)
        choice = choose_precision(cfg.precision, self.device.type, device_index=self.device.index)
        cfg.precision, self.precision_reason = choice.precision, choice.reason
        log.info("precision %s (%s)", choice.precision, choice.reason)
        if self.world > 1 and not torch.distributed.is_initialized():
            # Launched by torchrun: gloo on CPU, nccl on GPU.
            _join_process_group("nccl" if self.device.type == "cuda" else "gloo", self.world)
        os.makedirs(cfg.out_dir, exist_ok=True)
        self.ckpt_path = os.path.join(cfg.out_dir, "checkpoint.pt")
        self.arch = dict(PRESETS[cfg.model]) if cfg.model in PRESETS else None
        if self.arch is None:
            from .errors import ModelError

            raise ModelError(f"unknown model '{cfg.model}'", hint="known: " + ", ".join(PRESETS))
        self.arch.update(cfg.arch)
        self.arch["iters"] = cfg.iters
        torch.manual_seed(cfg.seed)
        self.model = build_model(self.arch).to(self.device)
        if cfg.init and not resume:
            self._init_from(cfg.init)
        if cfg.freeze:
            n = freeze_parameters(self.model, cfg.freeze)
            log.info("froze %d parameter tensors (%s)", n, ", ".join(cfg.freeze))
        # Gradients are averaged across processes; every rank starts from rank 0's weights.
        self.net = self.model
        if self.world > 1:
            self.net = torch.nn.parallel.DistributedDataParallel(self.model)
        self.trainable = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = torch.optim.AdamW(self.trainable, lr=cfg.lr, weight_decay=cfg.weight_decay, eps=1e-8)
        self.sched = torch.optim.lr_scheduler.OneCycleLR(
            self.opt, max_lr=cfg.lr, total_steps=cfg.steps + 100, pct_start=cfg.pct_start,
            cycle_momentum=False, anneal_strategy="linear",
        )
        self.step = 0
        self.history: list[dict] = []
        self.elapsed = 0.0
        if resume:
            if not os.path.exists(self.ckpt_path):
                from .errors import WeightsError

                # A mistyped --out would otherwise start over from step 0 and lose the run.
                raise WeightsError(f"no checkpoint to resume in '{cfg.out_dir}' ({self.ckpt_path} not found)",
                                   hint="check --out, or start a new run without --resume")
            remove_stale_temps(self.ckpt_path)
            self._resume()
        opts = D.PairOptions(rho=cfg.rho, photometric=cfg.photometric, blur=cfg.blur, noise=cfg.noise,
                             moving_objects=cfg.moving_objects, size=self.arch["image_size"])
        if cfg.pairs_b:
            a, b, _ = D.load_paired_folders(cfg.data, cfg.pairs_b)
            self.source = D.PairSource(a, opts, images_b=b)
        else:
            imgs, _ = D.load_folder(cfg.data)
            self.source = D.PairSource(imgs, opts)
        self.val = None
        if cfg.val:
            vimgs, _ = D.load_folder(cfg.val)
            self.val = D.eval_pairs(vimgs, cfg.val_per_image, seed=1234, opts=D.PairOptions(
                rho=cfg.rho, moving_objects=cfg.moving_objects, size=self.arch["image_size"]))
        self._stop = False
        self.diverged = False

    def _init_from(self, path: str):
        from .weights import load_weights

        src_model, _ = load_weights(path)
        own = self.model.state_dict()
        shared = {k: v for k, v in src_model.state_dict().items() if k in own and own[k].shape == v.shape}
        own.update(shared)
        self.model.load_state_dict(own)
        log.info("initialised %d tensors from %s", len(shared), path)

    def _resume(self):
        ck = load_checkpoint(self.ckpt_path)
        was = list(ck.get("train_config", {}).get("freeze", []))
        if was != list(self.cfg.freeze):
            from .errors import ModelError

            # The optimiser holds state for the trainable tensors only: another set cannot continue it.
            raise ModelError(f"the checkpoint in '{self.cfg.out_dir}' was trained with --freeze {was or 'none'}",
                             hint="resume with the same --freeze options")
        # The one-cycle schedule was built for the run's --steps (and 100 more): it cannot go further.
        total = ck["sched"].get("total_steps")
        if isinstance(total, int) and self.cfg.steps > total:
            from .errors import ModelError

            was = ck.get("train_config", {}).get("steps", total - 100)
            raise ModelError(f"the run in '{self.cfg.out_dir}' was started with --steps {was}: its one-cycle "
                             f"learning-rate schedule ends at step {total}, so it cannot resume to --steps "
                             f"{self.cfg.steps}",
                             hint=f"resume with --steps {total} or fewer, or start a new run with "
                                  f"--init {os.path.join(self.cfg.out_dir, self.cfg.model + '.pt')}")
        try:
            self.model.load_state_dict(ck["model"])
            self.opt.load_state_dict(ck["opt"])
            self.sched.load_state_dict(ck["sched"])
            self.step = int(ck["step"])
            self.history = list(ck.get("history", []))
            self.elapsed = float(ck.get("elapsed", 0.0))
            torch.set_rng_state(ck["torch_rng"])
        except Exception as e:  # a checkpoint of another model or options, or damaged state
            from .errors import WeightsError

            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise WeightsError(f"the checkpoint in '{self.cfg.out_dir}' does not fit this run: {first}",
                               hint="resume with the options it was started with") from None
        log.info("resumed from %s at step %d", self.ckpt_path, self.step)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def save_checkpoint(self):
        """Write the checkpoint (rank 0); EstimateError, and nothing written, when the weights are
        no longer finite (the checkpoint on disk stays the last good one)."""
        if not self.is_main:
            return
        from .atomic import atomic_write
        from .weights import tensors_sha256

        state = self.model.state_dict()
        if not all_finite(state):
            raise self._diverged("the weights are no longer finite")
        save_checkpoint_file({
            "format": CKPT_FORMAT, "model": state, "model_sha256": tensors_sha256(state),
            "opt": self.opt.state_dict(), "sched": self.sched.state_dict(), "step": self.step, "config": self.arch,
            "train_config": json.loads(json.dumps(asdict(self.cfg))), "history": self.history,
            "elapsed": self.elapsed, "torch_rng": torch.get_rng_state(),
        }, self.ckpt_path)
        with atomic_write(os.path.join(self.cfg.out_dir, "history.json"), "w") as f:
            json.dump(self.history, f, indent=1)

    def train_step(self) -> tuple[float, float]:
        cfg = self.cfg
        self.model.train()
        # Each rank takes its own slice of the global batch, so N processes see N x batch pairs per step.
        first = (self.step * self.world + self.rank) * cfg.batch
        src, tgt, gt = self.source.batch(cfg.seed, first, cfg.batch)
        src, tgt = torch.from_numpy(src).to(self.device), torch.from_numpy(tgt).to(self.device)
        gt = torch.from_numpy(gt).to(self.device)
        with _autocast(cfg):
            out = self.net(src, tgt, iters=cfg.iters, h1_jitter=cfg.scale2_jitter)
        loss = sequence_loss(out["disps"], gt, out["scale_iters"], cfg.alpha)
        if not torch.isfinite(loss.detach()).item():
            raise self._diverged(f"the loss is {float(loss.detach())}")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.trainable, 1.0)
        self.opt.step()
        self.sched.step()
        self.step += 1
        return float(loss.detach()), float(mace(out["disp"].detach(), gt))

    def _diverged(self, what: str):
        """The EstimateError that ends a run whose training diverged, naming the checkpoint kept."""
        from .errors import EstimateError

        self.diverged = True
        kept = load_step(self.ckpt_path)
        return EstimateError(
            f"training diverged at step {self.step + 1}: {what}; nothing exported",
            hint=(f"the last good checkpoint, of step {kept}, is kept in '{self.ckpt_path}'" if kept is not None
                  else "no checkpoint was written") + f"; lower --lr, now {self.cfg.lr:g}")

    def validate(self) -> float:
        src, tgt, gt = self.val
        errs = evaluate(self.model, src, tgt, gt, iters=self.cfg.iters, device=self.cfg.device)
        return float(errs.mean())

    def request_stop(self, *_):
        self._stop = True

    def run(self, progress=None) -> dict:
        cfg = self.cfg
        old = {s: signal.signal(s, self.request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        t_last, pairs_last = time.time(), 0
        run_loss, run_mace = None, None
        try:
            while self.step < cfg.steps and not self._stop:
                t0 = time.time()
                loss, m = self.train_step()
                self.elapsed += time.time() - t0
                run_loss = loss if run_loss is None else 0.95 * run_loss + 0.05 * loss
                run_mace = m if run_mace is None else 0.95 * run_mace + 0.05 * m
                pairs_last += cfg.batch * self.world
                rec = None
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    now = time.time()
                    rate = pairs_last / max(now - t_last, 1e-9)
                    t_last, pairs_last = now, 0
                    rec = {"step": self.step, "pairs": self.step * cfg.batch * self.world, "loss": round(run_loss, 4),
                           "train_mace": round(run_mace, 3), "lr": self.sched.get_last_lr()[0],
                           "pairs_per_s": round(rate, 2), "elapsed_s": round(self.elapsed, 1)}
                if self.is_main and self.val is not None and (self.step % cfg.val_every == 0 or self.step == cfg.steps):
                    rec = rec or {"step": self.step, "pairs": self.step * cfg.batch * self.world}
                    rec["val_mace"] = round(self.validate(), 4)
                if rec is not None and self.is_main:
                    self.history.append(rec)
                    log.info(json.dumps(rec))
                if progress is not None and self.is_main:
                    progress(self.step, run_loss, run_mace, self.history)
                if self.step % cfg.ckpt_every == 0:
                    self.save_checkpoint()
                if self.world > 1:
                    # A signal may reach the ranks a step apart: stop together or not at all.
                    flag = torch.tensor([float(self._stop)])
                    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
                    self._stop = bool(flag.item())
        finally:
            try:
                if not self.diverged:
                    self.save_checkpoint()
            finally:
                for s, h in old.items():
                    signal.signal(s, h)
        if self.world > 1:
            self._check_ranks_in_sync()
        return {"step": self.step, "stopped": self._stop, "history": self.history}

    def _check_ranks_in_sync(self):
        """Every rank writes the sha256 of its weights; DDP must have kept them identical."""
        import hashlib

        h = hashlib.sha256()
        for k, v in self.model.state_dict().items():
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
        with open(os.path.join(self.cfg.out_dir, f"weights_rank{self.rank}.sha256"), "w") as f:
            f.write(h.hexdigest() + "\n")
        torch.distributed.barrier()

    def provenance(self) -> dict:
        cfg = self.cfg
        vals = [h["val_mace"] for h in self.history if "val_mace" in h]
        return {
            "trained_with": "ihn train", "data": cfg.data, "val": cfg.val, "steps": self.step, "batch": cfg.batch,
            "pairs_seen": self.step * cfg.batch * self.world, "processes": self.world, "lr": cfg.lr, "schedule": f"one-cycle, {cfg.steps} steps",
            "rho": cfg.rho, "photometric": cfg.photometric, "moving_objects": cfg.moving_objects,
            "scale2_jitter": cfg.scale2_jitter, "freeze": list(cfg.freeze),
            "precision": cfg.precision, "precision_reason": self.precision_reason, "hardware": hardware(), "train_seconds": round(self.elapsed),
            "val_mace": vals[-1] if vals else None, "init": cfg.init,
            "exported": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    def export(self, path: str) -> str | None:
        from .weights import save_weights

        if not self.is_main:
            return None
        if not all_finite(self.model.state_dict()):
            from .errors import EstimateError

            raise EstimateError(f"refusing to export '{path}': the weights are not finite (the training diverged)")
        return save_weights(path, self.model, self.arch, self.cfg.model, self.provenance())
