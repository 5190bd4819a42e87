"""Training data and loop: the generator's ground truth, the loss, resume, export."""

import json
import os

import cv2
import numpy as np
import pytest
import torch

from ihn_cli import data as D
from ihn_cli import geometry as geo
from ihn_cli.train import Trainer, TrainConfig, mace, sequence_loss
from ihn_cli.model import PRESETS, build_model

# A tiny network (64x64 input, 32-d features): the same code paths, seconds per run.
TINY = {"dim": 32, "n1": 32, "n2": 16, "image_size": 64}


def texture(seed, wh=(320, 240)):
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, size=(wh[1] // 8, wh[0] // 8, 3)).astype(np.uint8)
    img = cv2.resize(img, wh, interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for i in range(3):
        cv2.imwrite(str(d / f"t{i}.png"), texture(i, (400, 300)))
    return d


def test_generator_ground_truth_agrees_with_opencv():
    """Warping the source by disp_to_H(disp) with OpenCV reproduces the target."""
    img = texture(0)
    rng = np.random.default_rng(0)
    src, tgt, disp = D.make_pair(img, rng, D.PairOptions())
    H = geo.disp_to_H(disp.astype(np.float64), 128, 128)
    warped = cv2.warpPerspective(src, H, (128, 128), flags=cv2.INTER_LINEAR)
    valid = cv2.warpPerspective(np.ones((128, 128), np.uint8), H, (128, 128)) > 0
    valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    err = np.abs(warped.astype(float) - tgt.astype(float))[valid].mean()
    assert valid.mean() > 0.3 and err < 4.0
    # And a wrong H (a 2 px shift) is clearly worse: the check can fail.
    H2 = geo.compose(np.array([[1, 0, 2], [0, 1, 0], [0, 0, 1.0]]), H)
    bad = cv2.warpPerspective(src, H2, (128, 128), flags=cv2.INTER_LINEAR)
    assert np.abs(bad.astype(float) - tgt.astype(float))[valid].mean() > 2 * err


def test_generator_is_deterministic_and_within_rho():
    ps = D.PairSource([texture(0), texture(1)], D.PairOptions(rho=16))
    a, b = ps.batch(7, 100, 4), ps.batch(7, 100, 4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert a[0].shape == (4, 3, 128, 128) and a[2].shape == (4, 4, 2)
    assert np.abs(a[2]).max() <= 16
    assert not np.array_equal(ps.batch(7, 104, 4)[2], a[2])


def test_moving_objects_and_photometric_change_the_source():
    img = texture(0)
    plain = D.make_pair(img, np.random.default_rng(1), D.PairOptions())
    moved = D.make_pair(img, np.random.default_rng(1), D.PairOptions(moving_objects=True), donor=texture(5))
    np.testing.assert_array_equal(plain[2], moved[2])  # same homography
    assert (plain[0] != moved[0]).any(axis=-1).mean() > 0.02  # but patches pasted on the source
    np.testing.assert_array_equal(plain[1], moved[1])


def test_unreadable_file_is_skipped(folder, caplog):
    (folder / "broken.jpg").write_bytes(b"not an image at all")
    imgs, names = D.load_folder(str(folder))
    assert names == ["t0.png", "t1.png", "t2.png"] and imgs[0].shape == (240, 320, 3)
    assert any("broken.jpg" in r.getMessage() for r in caplog.records)


def test_sequence_loss_weights():
    gt = torch.zeros(1, 4, 2)
    disps = [torch.full((1, 4, 2), 1.0), torch.full((1, 4, 2), 2.0)]
    # alpha^(K-k-1): 0.5 * 1 + 1 * 2
    assert float(sequence_loss(disps, gt, [2], 0.5)) == pytest.approx(2.5)
    assert float(sequence_loss(disps + disps, gt, [2, 2], 0.5)) == pytest.approx(5.0)
    assert float(mace(torch.tensor([[[3.0, 4.0]] * 4]), torch.zeros(1, 4, 2))) == pytest.approx(5.0)


def _cfg(folder, out, **kw):
    base = dict(data=str(folder), out_dir=str(out), steps=4, batch=2, lr=1e-3, rho=8.0, iters=2,
                precision="fp32", ckpt_every=100, log_every=1, arch=TINY, threads=1)
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.slow
def test_a_few_steps_lower_the_loss(folder, tmp_path):
    torch.manual_seed(0)
    cfg = _cfg(folder, tmp_path / "run", steps=40, batch=4, lr=2e-3, pct_start=0.1, seed=3)
    t = Trainer(cfg)
    # Fixed batch: optimise it repeatedly, the loss must fall.
    t.source = D.PairSource(t.source.images[:1], t.source.opts)
    losses = []
    for _ in range(cfg.steps):
        t.step = 0  # same pairs every step
        losses.append(t.train_step()[0])
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])


@pytest.mark.slow
def test_resume_equals_uninterrupted_run(folder, tmp_path):
    full = Trainer(_cfg(folder, tmp_path / "a", steps=4))
    full.run()
    half = Trainer(_cfg(folder, tmp_path / "b", steps=4))
    half._stop = False
    for _ in range(2):
        half.train_step()
    half.save_checkpoint()
    resumed = Trainer(_cfg(folder, tmp_path / "b", steps=4), resume=True)
    assert resumed.step == 2
    resumed.run()
    for (k, a), (_, b) in zip(full.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.equal(a, b), k
    assert resumed.sched.last_epoch == full.sched.last_epoch


def test_export_loads_through_registry_and_aligns(folder, tmp_path, monkeypatch):
    from ihn_cli.api import Aligner
    from ihn_cli import weights as W

    t = Trainer(_cfg(folder, tmp_path / "run", steps=2, val=str(folder), val_per_image=1, val_every=1))
    t.run()
    path = tmp_path / "w" / "ihn-1s.pt"
    os.makedirs(path.parent)
    sha = t.export(str(path))
    model, info = W.load_weights(str(path), expected_sha256=sha)
    assert info["meta"]["steps"] == 2 and info["meta"]["trained_with"] == "ihn train"
    assert info["meta"]["val_mace"] is not None and info["config"]["image_size"] == 64
    res = Aligner.from_file(str(path)).align(texture(1, (200, 150)), texture(1, (200, 150)))
    assert res.tgt_H_src.shape == (3, 3) and np.isfinite(res.tgt_H_src).all()
    hist = json.loads((tmp_path / "run" / "history.json").read_text())
    assert hist[-1]["step"] == 2 and "val_mace" in hist[-1]


TINY_ARGS = ["--iters", "2", "--rho", "8", "--precision", "fp32", "--arch", "dim=32", "--arch", "n1=32",
             "--arch", "image_size=64", "--threads", "1", "--log-every", "1"]


@pytest.mark.slow
def test_ddp_two_processes_end_identical_and_match_one_process(folder, tmp_path):
    """torchrun with 2 CPU processes (gloo) x batch 2 == 1 process x batch 4 on the same pairs."""
    import subprocess
    import sys

    from ihn_cli.weights import load_weights

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ddp = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "ihn_cli",
           "train", str(folder), "--steps", "3", "--batch-size", "2", "--out", str(ddp), *TINY_ARGS]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    shas = {(ddp / f"weights_rank{i}.sha256").read_text() for i in range(2)}
    assert len(shas) == 1
    one = tmp_path / "one"
    r = subprocess.run([sys.executable, "-m", "ihn_cli", "train", str(folder), "--steps", "3", "--batch-size", "4",
                        "--out", str(one), *TINY_ARGS], env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    a, info_a = load_weights(str(ddp / "ihn-1s.pt"))
    b, _ = load_weights(str(one / "ihn-1s.pt"))
    assert info_a["meta"]["processes"] == 2 and info_a["meta"]["pairs_seen"] == 12
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.allclose(x, y, atol=1e-4), k


def test_cli_train_skips_corrupt_file_and_exports(folder, tmp_path):
    from click.testing import CliRunner

    from ihn_cli.cli import main

    (folder / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    out = tmp_path / "run"
    res = CliRunner().invoke(main, ["train", str(folder), "--steps", "2", "--batch-size", "2", "--out", str(out),
                                    *TINY_ARGS])
    assert res.exit_code == 0, res.output
    assert "wrote" in res.stderr and (out / "ihn-1s.pt").exists() and (out / "checkpoint.pt").exists()
    assert "corrupt.png" in (out / "train.log").read_text()
    res = CliRunner().invoke(main, ["train", str(folder), "--arch", "depth=3", "--out", str(tmp_path / "refused")])
    assert res.exit_code == 2 and "expected KEY=VALUE" in res.stderr


def test_scale2_jitter_moves_only_the_training_start_of_scale_2():
    torch.manual_seed(0)
    m = build_model({**PRESETS["ihn-2s"], **TINY, "iters": 2})
    src, tgt = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    m.train()
    torch.manual_seed(1)
    plain = m(src, tgt)
    torch.manual_seed(1)
    jittered = m(src, tgt, h1_jitter=4.0)
    k = plain["scale_iters"][0]
    # Scale 1 is untouched; scale 2 starts from a different H_1, so its composed answers move.
    for a, b in zip(plain["disps"][:k], jittered["disps"][:k]):
        torch.testing.assert_close(a, b)
    assert (plain["disps"][k] - jittered["disps"][k]).abs().max() > 0.5
    assert (plain["disps"][k] - jittered["disps"][k]).abs().max() < 4.0 + 1.0  # at most the jitter (+ one step)
    m.eval()  # inference ignores it
    with torch.no_grad():
        torch.testing.assert_close(m(src, tgt)["disp"], m(src, tgt, h1_jitter=4.0)["disp"])


@pytest.mark.slow
def test_scale2_jitter_trains_and_is_recorded(folder, tmp_path):
    cfg = _cfg(folder, tmp_path / "j", steps=2, model="ihn-2s", scale2_jitter=3.0)
    t = Trainer(cfg)
    t.run()
    assert t.provenance()["scale2_jitter"] == 3.0


@pytest.mark.slow
def test_freeze_scale1_keeps_the_scale1_path_and_trains_scale_2(folder, tmp_path):
    cfg = _cfg(folder, tmp_path / "f", steps=2, model="ihn-2s", scale2_jitter=2.0, freeze=["scale1"])
    t = Trainer(cfg)
    before = {k: v.clone() for k, v in t.model.state_dict().items()}
    t.run()
    after = t.model.state_dict()
    frozen = [k for k in before if k.startswith(("encoder.stem", "encoder.unit", "encoder.proj_q", "est1."))]
    trained = [k for k in before if k.startswith(("encoder.proj_h", "est2.")) and after[k].is_floating_point()]
    assert frozen and trained
    for k in frozen:
        torch.testing.assert_close(after[k], before[k], rtol=0, atol=0)
    assert any(not torch.equal(after[k], before[k]) for k in trained)
    assert t.provenance()["freeze"] == ["scale1"]


def test_freeze_prefix_that_matches_nothing_is_refused(folder, tmp_path):
    from ihn_cli.errors import ModelError

    with pytest.raises(ModelError, match="matches no parameter"):
        Trainer(_cfg(folder, tmp_path / "g", steps=1, freeze=["est9."]))


@pytest.mark.slow
def test_resume_with_another_freeze_set_is_refused(folder, tmp_path):
    from ihn_cli.errors import ModelError

    out = tmp_path / "r"
    Trainer(_cfg(folder, out, steps=1, model="ihn-2s", freeze=["est1."])).run()
    with pytest.raises(ModelError, match="trained with --freeze"):
        Trainer(_cfg(folder, out, steps=2, model="ihn-2s"), resume=True)
    t = Trainer(_cfg(folder, out, steps=2, model="ihn-2s", freeze=["est1."]), resume=True)
    assert t.step == 1


def test_init_weights_from_a_graph_that_carries_them(folder, tmp_path):
    # The shipped models are graphs: --init-weights takes one, every tensor exactly as stored.
    pytest.importorskip("onnx")
    from test_graphweights import _graph

    from ihn_cli.graphweights import embed_state

    trainer = Trainer(_cfg(folder, tmp_path / "a"))
    source = trainer.model
    for p in source.parameters():
        torch.nn.init.normal_(p, std=0.1)
    proto = _graph(source, config=trainer.arch)
    embed_state(proto, source.state_dict())
    (tmp_path / "m.onnx").write_bytes(proto.SerializeToString())
    t = Trainer(_cfg(folder, tmp_path / "b", init=str(tmp_path / "m.onnx")))
    a, b = source.state_dict(), t.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # Stored as float16 (as ihn export writes them): the weights rounded so, as float32.
    from test_graphweights import _read_by

    from ihn_cli.graphweights import store_float16

    store_float16(_read_by(proto), a)
    (tmp_path / "h.onnx").write_bytes(proto.SerializeToString())
    b = Trainer(_cfg(folder, tmp_path / "c", init=str(tmp_path / "h.onnx"))).model.state_dict()
    rounded = {k: v.half().float() if v.numel() >= 64 else v for k, v in a.items()}
    assert all(b[k].dtype == torch.float32 and torch.equal(rounded[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], b[k]) for k in a)
