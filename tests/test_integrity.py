"""Weights and checkpoints that are damaged, missing or hostile; ``ihn train``'s failures."""

from __future__ import annotations

import io
import os
import pickle

import cv2
import numpy as np
import pytest
import torch
from cli_support import ihn, make_pair, make_weights, tiny_config

from ihn_cli import weights as W
from ihn_cli.errors import WeightsError

TRAIN_ARGS = ["--steps", "2", "--batch-size", "2", "--iters", "2", "--rho", "8", "--precision", "fp32",
              "--arch", "dim=32", "--arch", "n1=32", "--arch", "image_size=64", "--threads", "1"]


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        img = cv2.resize(rng.integers(0, 256, (30, 40, 3), dtype=np.uint8), (320, 240), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(d / f"t{i}.png"), img)
    return d


def _zero_inside_a_tensor(path, n=64):
    """Zero ``n`` bytes in the middle of the largest tensor's stored bytes (the file still unpickles)."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    key = max(blob["state_dict"], key=lambda k: blob["state_dict"][k].numel())
    raw = blob["state_dict"][key].contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
    data = bytearray(open(path, "rb").read())
    mid = len(raw) // 2
    at = data.find(raw[mid:mid + 256])
    assert at > 0 and raw[mid:mid + n] != bytes(n)
    data[at:at + n] = bytes(n)
    open(path, "wb").write(bytes(data))


def test_zeroed_bytes_inside_a_tensor_are_refused(tmp_path):
    path = str(tmp_path / "w.pt")
    make_weights(path)
    _zero_inside_a_tensor(path)
    with pytest.raises(WeightsError, match="its tensors do not match their recorded checksum"):
        W.load_weights(path)
    make_pair(tmp_path)
    r = ihn(["align", tmp_path / "a.png", tmp_path / "b.png", "--weights", path])
    assert r.exit_code == 7 and r.stderr.count("\n") == 1


def test_files_without_a_tensor_checksum_still_load(tmp_path):
    path = tmp_path / "old.pt"
    make_weights(path)
    blob = torch.load(path, map_location="cpu", weights_only=True)
    del blob["tensors_sha256"]
    torch.save(blob, path)
    model, info = W.load_weights(path)
    assert "tensors_sha256" not in info


def test_shipped_weights_carry_a_checksum_that_matches():
    onnx = pytest.importorskip("onnx")
    for name, entry in W.list_models().items():
        if not entry.get("file"):
            continue
        model, info = W.load_named(name)  # the file's sha256 checked, then its tensors' (else WeightsError)
        assert info["tensors_sha256"] == W.tensors_sha256(model.state_dict()), name
        graphs = [entry["file"]] + [entry[k]["file"] for k in ("onnx_int8",) if k in entry]
        for file in graphs:  # no exporter's debugging records (stack traces, the exporting machine's paths)
            proto = onnx.load(str(W.weights_dir() / file))
            assert not any(n.metadata_props or n.doc_string for n in proto.graph.node), file


def test_config_with_iters_0_is_a_weights_error(tmp_path):
    from ihn_cli.model import build_model

    config = tiny_config("ihn-1s")
    model = build_model(config)
    path = tmp_path / "w.pt"
    W.save_weights(path, model, {**config, "iters": 0}, "bad")
    with pytest.raises(WeightsError, match=r"invalid config: iters=0 \(expected an integer from 1 to 1000\)"):
        W.load_weights(path)
    make_pair(tmp_path)
    r = ihn(["align", tmp_path / "a.png", tmp_path / "b.png", "--weights", path])
    assert r.exit_code == 7


@pytest.mark.slow
def test_resume_without_a_checkpoint_is_refused(folder, tmp_path):
    for out in (tmp_path / "typo", tmp_path / "empty"):
        if out.name == "empty":
            out.mkdir()
        r = ihn(["train", folder, "--out", out, "--resume", *TRAIN_ARGS])
        assert r.exit_code == 7, r.stderr
        assert r.stderr.startswith("Error: no checkpoint to resume")
        assert not (out / "checkpoint.pt").exists() and not (out / "train.log").exists()
    assert not (tmp_path / "typo").exists()


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch /tmp/ihn-pwned-by-checkpoint",))


@pytest.mark.parametrize("how", ["malicious", "truncated", "empty", "other dict"])
def test_bad_checkpoint_on_resume_is_exit_7(folder, tmp_path, how):
    out = tmp_path / "run"
    r = ihn(["train", folder, "--out", out, *TRAIN_ARGS])
    assert r.exit_code == 0, r.stderr
    ck = out / "checkpoint.pt"
    if how == "malicious":
        ck.write_bytes(pickle.dumps(_Evil(), protocol=2))
    elif how == "truncated":
        ck.write_bytes(ck.read_bytes()[: ck.stat().st_size // 2])
    elif how == "empty":
        ck.write_bytes(b"")
    else:
        buf = io.BytesIO()
        torch.save({"format": "ihn-cli-checkpoint", "model": {}, "step": "x"}, buf)
        ck.write_bytes(buf.getvalue())
    (out / "checkpoint.pt.12345.tmp").write_bytes(b"")  # left by an older kill -9
    (out / ".checkpoint.pt.abcd1234.tmp").write_bytes(b"half")
    r = ihn(["train", folder, "--out", out, "--resume", *TRAIN_ARGS])
    assert r.exit_code == 7, r.stderr
    assert r.stderr.count("\n") == 1 and "unexpected" not in r.stderr and len(r.stderr) < 300
    assert not os.path.exists("/tmp/ihn-pwned-by-checkpoint")


def test_resume_removes_stale_temporary_files(folder, tmp_path):
    out = tmp_path / "run"
    assert ihn(["train", folder, "--out", out, *TRAIN_ARGS]).exit_code == 0
    stale = [out / "checkpoint.pt.12345.tmp", out / ".checkpoint.pt.abcd1234.tmp", out / ".history.json.x1y2z3w4.tmp"]
    for p in stale:
        p.write_bytes(b"")
    keep = out / "notes.tmp"
    keep.write_text("mine")
    r = ihn(["train", folder, "--out", out, "--resume", *TRAIN_ARGS[:1], "3", *TRAIN_ARGS[2:]])
    assert r.exit_code == 0, r.stderr
    assert not any(p.exists() for p in stale) and keep.exists()


def test_damaged_checkpoint_tensors_are_refused(folder, tmp_path):
    out = tmp_path / "run"
    assert ihn(["train", folder, "--out", out, *TRAIN_ARGS]).exit_code == 0
    from ihn_cli.train import load_checkpoint

    ck = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)
    key = max(ck["model"], key=lambda k: ck["model"][k].numel())
    assert ck["model"][key].abs().sum() > 0
    ck["model"][key] = torch.zeros_like(ck["model"][key])
    torch.save(ck, out / "checkpoint.pt")
    with pytest.raises(WeightsError, match="do not match their recorded checksum"):
        load_checkpoint(str(out / "checkpoint.pt"))


def test_train_warnings_reach_stderr_and_a_failed_run_leaves_nothing(folder, tmp_path):
    (folder / "broken.jpg").write_bytes(b"not an image")
    out = tmp_path / "run"
    r = ihn(["train", folder, "--out", out, *TRAIN_ARGS])
    assert r.exit_code == 0, r.stderr
    assert "Warning: skipping" in r.stderr and "broken.jpg" in r.stderr
    empty = tmp_path / "no-images"
    empty.mkdir()
    out2 = tmp_path / "run2"
    r = ihn(["train", empty, "--out", out2, *TRAIN_ARGS])
    assert r.exit_code != 0 and r.stderr.startswith("Error: ")
    assert not out2.exists()


def test_unwritable_export_fails_before_training(folder, tmp_path):
    out = tmp_path / "run"
    r = ihn(["train", folder, "--out", out, "--export", "/proc/ihn.pt", *TRAIN_ARGS])
    assert r.exit_code == 4 and r.stderr.startswith("Error: cannot write '/proc/ihn.pt'")
    assert not out.exists()  # no checkpoint, no train.log: nothing was trained
    r = ihn(["train", folder, "--out", out, "--export", tmp_path / "new" / "dir" / "w.pt", *TRAIN_ARGS])
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "new" / "dir" / "w.pt").exists()
