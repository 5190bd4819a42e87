"""ihn train against bad values: a run that diverges exports nothing, a resume past the run's
schedule is refused up front, bad options are usage errors, a distributed run left alone does not
wait for ever."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from cli_support import ihn

import ihn_cli

TINY_ARGS = ["--iters", "2", "--rho", "8", "--precision", "fp32", "--arch", "dim=32", "--arch", "n1=32",
             "--arch", "n2=16", "--arch", "image_size=64", "--batch-size", "2", "--threads", "1"]


@pytest.fixture()
def folder(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        img = cv2.resize(rng.uniform(0, 255, (30, 40, 3)).astype(np.uint8), (320, 240), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(d / f"t{i}.png"), img)
    return d


def test_a_run_that_diverges_stops_exports_nothing_and_keeps_the_last_good_checkpoint(folder, tmp_path):
    from ihn_cli.train import load_checkpoint

    out = tmp_path / "run"
    r = ihn(["train", folder, "--out", out, "--steps", "3", "--lr", "1e9", "--ckpt-every", "1", *TINY_ARGS])
    assert r.exit_code == 8, r.stderr
    assert "Error: training diverged at step 2: the loss is nan; nothing exported" in r.stderr
    assert f"the last good checkpoint, of step 1, is kept in '{out / 'checkpoint.pt'}'" in r.stderr
    assert not (out / "ihn-1s.pt").exists()
    ck = load_checkpoint(str(out / "checkpoint.pt"))
    assert ck["step"] == 1 and all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())


def test_weights_that_are_not_finite_are_neither_checkpointed_nor_exported(folder, tmp_path):
    from ihn_cli.errors import EstimateError
    from ihn_cli.train import Trainer, TrainConfig

    cfg = TrainConfig(data=str(folder), out_dir=str(tmp_path / "run"), steps=2, batch=2, iters=2, rho=8.0,
                      precision="fp32", arch={"dim": 32, "n1": 32, "n2": 16, "image_size": 64}, threads=1)
    t = Trainer(cfg)
    with torch.no_grad():
        next(t.model.parameters()).fill_(float("nan"))
    with pytest.raises(EstimateError, match="the weights are no longer finite"):
        t.save_checkpoint()
    with pytest.raises(EstimateError, match="refusing to export .*: the weights are not finite"):
        t.export(str(tmp_path / "w.pt"))
    assert not (tmp_path / "run" / "checkpoint.pt").exists() and not (tmp_path / "w.pt").exists()


def test_resuming_past_the_schedule_is_refused_up_front(folder, tmp_path):
    out = tmp_path / "run"
    assert ihn(["train", folder, "--out", out, "--steps", "1", *TINY_ARGS]).exit_code == 0
    r = ihn(["train", folder, "--out", out, "--steps", "130", "--resume", *TINY_ARGS])
    assert r.exit_code == 6
    assert "was started with --steps 1: its one-cycle learning-rate schedule ends at step 101" in r.stderr
    assert "resume with --steps 101 or fewer" in r.stderr


@pytest.mark.parametrize("args, message", [
    (["--lr", "nan"], "'--lr': nan is not a finite number"),
    (["--lr", "inf"], "'--lr': inf is not a finite number"),
    (["--lr", "-1"], "'--lr': -1 is not in the range x>0"),
    (["--lr", "0"], "'--lr': 0 is not in the range x>0"),
    (["--weight-decay", "nan"], "'--weight-decay': nan is not a finite number"),
    (["--alpha", "nan"], "'--alpha': nan is not a finite number"),
    (["--alpha", "1e300"], "'--alpha': 1e300 is not in the range 0<=x<=1"),
    (["--iters", "1000"], "'--iters' / '-k': 1000 is not in the range 1<=x<=32"),
    (["--device", "bogus"], "'bogus' is not auto, cpu, cuda or cuda:N"),
    (["--arch", "dim=-5"], "'dim=-5': dim must be from 8 to 4096"),
    (["--arch", "radius=100"], "'radius=100': radius must be from 1 to 16"),
])  # fmt: skip
def test_bad_training_values_are_usage_errors(folder, tmp_path, args, message):
    out = tmp_path / "run"
    r = ihn(["train", folder, "--out", out, "--steps", "1", *args])
    assert r.exit_code == 2 and message in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not out.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_a_cuda_device_that_is_not_here_is_a_usage_error(folder, tmp_path):
    r = ihn(["train", folder, "--out", tmp_path / "run", "--steps", "1", "--device", "cuda:0"])
    assert r.exit_code == 2 and "this machine has no CUDA device(s)" in r.stderr


def test_an_unwritable_run_folder_is_exit_4(folder, tmp_path):
    (tmp_path / "file").write_text("")
    r = ihn(["train", folder, "--out", tmp_path / "file" / "run", "--steps", "1", *TINY_ARGS])
    assert r.exit_code == 4 and r.stderr.startswith("Error: cannot write the run folder "), r.stderr


@pytest.mark.parametrize("env", [{"WORLD_SIZE": "abc"}, {"RANK": "x"}, {"WORLD_SIZE": "2", "RANK": "5"}])
def test_bad_distributed_variables_are_usage_errors(folder, tmp_path, env):
    r = ihn(["train", folder, "--out", tmp_path / "run", "--steps", "1", *TINY_ARGS], env=env)
    assert r.exit_code == 2 and "(set by torchrun;" in r.stderr, r.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _alone(folder, tmp_path, prelude: str):
    """``ihn train`` as rank 0 of 2 with no rank 1: ``prelude`` runs first in the process."""
    script = prelude + f"""
import sys
sys.argv = ["ihn", "train", {str(folder)!r}, "--out", {str(tmp_path / "run")!r}, "--steps", "1", *{TINY_ARGS!r}]
from ihn_cli.cli import run
run()
"""
    env = {**os.environ, "PYTHONPATH": str(Path(ihn_cli.__file__).resolve().parent.parent), "WORLD_SIZE": "2", "RANK": "0",
           "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(_free_port())}
    return subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_a_distributed_run_alone_stops_after_the_rendezvous_timeout(folder, tmp_path):
    r = _alone(folder, tmp_path, "import ihn_cli.limits as L\nL.RENDEZVOUS_TIMEOUT_S = 1\n")
    assert r.returncode == 1 and "did not meet within 1 s" in r.stderr, r.stderr[-2000:]


@pytest.mark.slow
def test_sigterm_during_the_rendezvous_is_honoured(folder, tmp_path):
    # SIGTERM one second into the (real) rendezvous, which blocks in C++ code.
    prelude = """
import os, signal, threading
import torch.distributed as dist
real = dist.init_process_group
def init(*a, **kw):
    threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM)).start()
    return real(*a, **kw)
dist.init_process_group = init
"""
    r = _alone(folder, tmp_path, prelude)
    assert r.returncode == 143 and r.stderr.endswith("Error: terminated (SIGTERM)\n"), r.stderr[-2000:]
