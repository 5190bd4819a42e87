"""Sequences: reading frames, chaining links to the reference, stabilised output, ``ihn align --sequence``."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from cli_support import ihn, make_weights
from torch import nn

from ihn_cli import geometry as geo
from ihn_cli import sequence as sq
from ihn_cli.api import Aligner
from ihn_cli.errors import InputError, OutputError
from ihn_cli.model import PRESETS
from ihn_cli.pipeline import NETWORK
from ihn_cli.weights import resolve_onnx
from test_refine import texture

FW, FH = 96, 80  # frame size
N = 6  # frames


def pan(k: int) -> np.ndarray:
    """``big_H_frame`` of frame k: where frame k's pixels sit in the big texture (a slow pan with a
    slight rotation)."""
    th = np.deg2rad(0.4 * k)
    return np.array([[np.cos(th), -np.sin(th), 40 + 2.0 * k], [np.sin(th), np.cos(th), 30 + 1.0 * k], [0, 0, 1]])


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    """N frames panned across a texture, as PNG files whose names sort in frame order."""
    d = tmp_path_factory.mktemp("frames")
    big = texture(200, 240, seed=6)
    for k in range(N):
        f = cv2.warpPerspective(big, pan(k), (FW, FH), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        cv2.imwrite(str(d / f"f{k:03d}.png"), f[:, :, ::-1])
    (d / "notes.txt").write_text("not an image")
    return d


def true_ref_H(k: int, ref: int) -> np.ndarray:
    """``ref_H_k``: frame k's pixel -> the reference frame's pixel showing the same texture point."""
    return geo.compose(np.linalg.inv(pan(ref)), pan(k))


class Constant(nn.Module):
    def __init__(self, H):
        super().__init__()
        self.H = torch.as_tensor(np.asarray(H, np.float32))

    def forward(self, src, tgt, iters=6, scales=None):
        B = src.shape[0]
        return {"H": self.H.expand(B, 3, 3).clone(), "disp": torch.zeros(B, 4, 2), "disps": [], "mask": None}


def test_chain_to_reference_is_the_product_of_the_links():
    rng = np.random.default_rng(0)
    links = [None] + [geo.disp_to_H(rng.uniform(-3, 3, (4, 2)), FH, FW) for _ in range(4)]
    first = sq.chain_to_reference(links, 0)
    np.testing.assert_array_equal(first[0], np.eye(3))
    np.testing.assert_allclose(first[3], geo.normalize(links[1] @ links[2] @ links[3]), atol=1e-12)
    mid = sq.chain_to_reference(links, 2)
    np.testing.assert_allclose(mid[4], geo.normalize(links[3] @ links[4]), atol=1e-12)
    np.testing.assert_allclose(mid[0], geo.normalize(np.linalg.inv(links[1] @ links[2])), atol=1e-12)
    for k in range(5):  # one chain is the other seen from another frame
        np.testing.assert_allclose(mid[k], geo.compose(mid[0], first[k]), atol=1e-9)


def test_read_frames_folder_every_and_errors(frames_dir, tmp_path):
    frames = list(sq.read_frames(frames_dir, every=2))
    assert [f.index for f in frames] == [0, 2, 4]
    assert [f.file.rsplit("/", 1)[-1] for f in frames] == ["f000.png", "f002.png", "f004.png"]
    assert frames[0].image.shape == (FH, FW, 3) and frames[0].time_s is None
    with pytest.raises(InputError, match="^sequence not found"):
        list(sq.read_frames(tmp_path / "nope"))
    with pytest.raises(InputError, match="^no images in folder"):
        list(sq.read_frames(tmp_path))
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(InputError, match="^not a folder or a video"):
        list(sq.read_frames(tmp_path / "x.txt"))
    (tmp_path / "bad.avi").write_bytes(b"not a video")
    with pytest.raises(InputError, match="bad.avi"):
        list(sq.read_frames(tmp_path / "bad.avi"))


def test_read_frames_video(frames_dir, tmp_path):
    path = str(tmp_path / "v.avi")
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (FW, FH))
    if not vw.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for f in sq.read_frames(frames_dir):
        vw.write(f.image[:, :, ::-1].copy())
    vw.release()
    frames = list(sq.read_frames(path, every=3))
    assert [f.index for f in frames] == [0, 3]
    assert frames[1].time_s == pytest.approx(0.3) and frames[0].file is None
    ref = cv2.imread(str(frames_dir / "f003.png"))[:, :, ::-1].astype(int)
    got = frames[1].image.astype(int)
    # JPEG-compressed (this fine colour texture loses ~11 levels), but in RGB order and the right frame.
    diff = np.abs(got - ref).mean()
    assert diff < 0.5 * np.abs(got - ref[:, :, ::-1]).mean() and diff < 15
    other = cv2.imread(str(frames_dir / "f004.png"))[:, :, ::-1].astype(int)
    assert diff < 0.5 * np.abs(got - other).mean()


def test_composition_exact_with_a_constant_network(frames_dir):
    Hm = geo.disp_to_H(np.array([[1.0, -0.5], [0.5, 1.0], [-1.0, 0.5], [0.5, -1.0]]), 128, 128)
    Hm = Hm.astype(np.float32).astype(np.float64)  # what the network answers, exactly
    al = Aligner(Constant(Hm), dict(PRESETS["ihn-1s"]), device="cpu", pipeline=NETWORK)
    link = geo.model_to_image_H(Hm, (FW, FH), (FW, FH))
    for reference, ref in (("first", 0), ("middle", N // 2)):
        recs = list(sq.run_sequence(al, frames_dir, reference=reference, batch_size=4, confidence="none"))
        assert [r["frame"] for r in recs] == list(range(N))
        assert all(r["reference"] == ref for r in recs)
        assert recs[0]["previous"] is None and recs[0]["H_to_previous"] is None
        for k, r in enumerate(recs):
            want = np.linalg.matrix_power(link, k - ref) if k >= ref else np.linalg.matrix_power(
                np.linalg.inv(link), ref - k)
            np.testing.assert_allclose(r["H_to_reference"], geo.normalize(want), atol=1e-9)
            if k:
                assert r["previous"] == k - 1
                np.testing.assert_allclose(r["H_to_previous"], link, atol=1e-12)
                # H_to_ref of k is H_to_ref of k-1 times the link, exactly as composed.
                np.testing.assert_allclose(r["H_to_reference"],
                                           geo.compose(recs[k - 1]["H_to_reference"], r["H_to_previous"]),
                                           atol=1e-9)
        json.dumps(recs, allow_nan=False)


def test_pan_recovered_and_stabilized(frames_dir, tmp_path):
    # An identity "network" + ECC: the links are recovered from the images; their chain must match the pan.
    al = Aligner(Constant(np.eye(3)), dict(PRESETS["ihn-1s"]), device="cpu")
    out = tmp_path / "stable"
    recs = list(sq.run_sequence(al, frames_dir, reference="middle", stabilized=out, every=1, batch_size=2,
                                refine="ecc", confidence="fast"))
    ref = N // 2
    for k, r in enumerate(recs):
        assert geo.corner_error(np.array(r["H_to_reference"]), true_ref_H(k, ref), FH, FW) < 0.1, k
        if k:
            assert r["refined"] is True and r["refine_status"] == "ok" and r["confidence"]["score"] > 0.9
        assert r["stabilized"] == str(out / f"{k:06d}.png")
    # Every stabilised frame shows the reference frame where it overlaps it.
    reference = cv2.imread(str(frames_dir / f"f{ref:03d}.png")).astype(int)
    for k in (0, N - 1):
        st = cv2.imread(str(out / f"{k:06d}.png")).astype(int)
        assert st.shape == reference.shape
        inner = (slice(15, FH - 15), slice(15, FW - 15))
        assert np.abs(st[inner] - reference[inner]).mean() < 4
    with pytest.raises(OutputError, match="does not exist"):
        list(sq.run_sequence(al, frames_dir, stabilized=tmp_path / "no" / "dir"))


def test_cli_sequence(frames_dir, tmp_path):
    w = str(tmp_path / "tiny.pt")
    make_weights(w, "ihn-1s", name="tiny-1s")
    out = tmp_path / "st"
    r = ihn(["align", "--sequence", frames_dir, "--weights", w, "--iters", 2, "--every", 2, "--stabilized", out,
             "--confidence", "full"])
    assert r.exit_code == 0, r.stderr
    # random-init weights: the links' answers may be doubtful, which one line says
    assert re.fullmatch(r"3 frames in \d+\.\d\d s \(\d+\.\d\d fps\)\n"
                        r"(Warning: (\d doubtful|\d failed|\d doubtful and \d failed) frame links of 2 \(see their \"status\"\)\n)?",
                        r.stderr), r.stderr
    recs = [json.loads(line) for line in r.stdout.splitlines()]
    assert [rec["frame"] for rec in recs] == [0, 2, 4] and [rec["previous"] for rec in recs] == [None, 0, 2]
    assert list(recs[1]) == ["frame", "file", "time_s", "size", "reference", "previous", "H_to_reference",
                             "H_to_previous", "anchor", "anchor_frame", "anchor_status", "confidence", "status",
                             "refined", "refine_status", "elapsed_ms", "engine", "stabilized"]
    assert recs[0]["anchor"] is None and {rec["anchor"] for rec in recs[1:]} <= {"reference", "chain"}
    assert recs[1]["size"] == [FW, FH] and recs[1]["confidence"]["mode"] == "full"
    assert sorted(p.name for p in out.iterdir()) == ["000000.png", "000002.png", "000004.png"]
    r = ihn(["align", "--sequence", frames_dir, "--weights", w, "--iters", 2, "--every", 2, "--anchor", "chain"])
    assert r.exit_code == 0, r.stderr
    recs = [json.loads(line) for line in r.stdout.splitlines()]
    assert [(rec["anchor"], rec["anchor_status"]) for rec in recs] == [(None, None), ("chain", "off"), ("chain", "off")]
    np.testing.assert_allclose(recs[2]["H_to_reference"],
                               geo.compose(recs[1]["H_to_reference"], recs[2]["H_to_previous"]), atol=1e-9)

    for args, msg in ((["a.png", "b.png"], "give either SRC TGT"), (["-o", "x.png"], "-o cannot be used"),
                      (["--min-confidence", "0.5"], "--min-confidence cannot be used")):
        r = ihn(["align", "--sequence", frames_dir, *args])
        assert r.exit_code == 2 and msg in r.stderr
    r = ihn(["align", "a.png", "b.png", "--every", "2"])
    assert r.exit_code == 2 and "--every needs --sequence" in r.stderr
    r = ihn(["align", "a.png", "b.png", "--anchor", "chain"])
    assert r.exit_code == 2 and "--anchor needs --sequence" in r.stderr
    # Fails before any work: the weights file does not exist either (that would be exit 7).
    r = ihn(["align", "--sequence", tmp_path / "missing", "--weights", tmp_path / "none.pt"])
    assert r.exit_code == 3 and r.stderr == f"Error: sequence not found: '{tmp_path / 'missing'}'\n"
    r = ihn(["align", "--sequence", frames_dir, "--stabilized", tmp_path / "no" / "dir", "--weights", w])
    assert r.exit_code == 4 and "does not exist" in r.stderr


def test_cli_sequence_records_say_the_engine(frames_dir, tmp_path):
    w = str(tmp_path / "tiny.pt")
    make_weights(w, "ihn-1s", name="tiny-1s")
    quick = ["--every", 2, "--refine", "none", "--confidence", "none"]
    r = ihn(["align", "--sequence", frames_dir, "--weights", w, "--iters", 2, *quick])
    assert r.exit_code == 0, r.stderr
    assert [json.loads(line)["engine"] for line in r.stdout.splitlines()] == ["torch"] * 3  # a weights file
    r = ihn(["align", "--sequence", frames_dir, "--weights", w, "--engine", "onnx", *quick])
    assert (r.exit_code, r.stdout) == (6, "")
    assert r.stderr == "Error: --engine onnx needs an ONNX graph (export one with `ihn export --weights FILE`)\n"
    # The onnx engine's records: test_sequence_on_the_onnx_engine_never_imports_torch.


@pytest.mark.slow
def test_sequence_on_the_onnx_engine_never_imports_torch(frames_dir):
    if resolve_onnx("ihn-1s") is None:
        pytest.skip("no shipped ONNX graph for ihn-1s")
    code = ("import sys; from ihn_cli.cli import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n    code = e.code\n"
            "sys.stderr.write('TORCH=%s EXIT=%s' % ('torch' in sys.modules, code))")
    r = subprocess.run([sys.executable, "-c", code, "align", "--sequence", str(frames_dir), "--every", "2",
                        "--engine", "onnx"], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, CUDA_VISIBLE_DEVICES=""))
    assert r.stderr.endswith("TORCH=False EXIT=0"), r.stderr
    recs = [json.loads(line) for line in r.stdout.splitlines()]
    assert [rec["engine"] for rec in recs] == ["onnx"] * 3
    assert recs[0]["anchor"] is None and {rec["anchor"] for rec in recs[1:]} <= {"reference", "chain"}


# ----------------------------------------------------------------------------------------------
# anchoring: frames refined against the reference or a key frame instead of only chained


class BiasedLinks:
    """A stand-in for an Aligner whose every link is the truth moved by ``bias`` px in x (frame
    pixels): chaining those links drifts by ``bias`` px per link."""

    engine = SimpleNamespace(name="biased")

    def __init__(self, truth_links, bias: float):
        self.truth, self.bias, self.calls = truth_links, bias, 0

    def align_batch(self, pairs, batch_size, on_error, **kw):
        from ihn_cli.api import AlignResult

        out = []
        for src, _ in pairs:
            self.calls += 1
            H = geo.compose(np.array([[1, 0, self.bias], [0, 1, 0], [0, 0, 1.0]]), self.truth[self.calls])
            wh = (src.shape[1], src.shape[0])
            out.append(AlignResult(H, wh, wh, "biased", 6, 2, 0.0))
        return out


# Larger frames than above: the full-resolution refinement's fit needs some dozens of 16 px cells.
AW, AH = 192, 160


def write_frames(d, big_H_frames, seed=6, noise=0.0):
    """One ``AW x AH`` frame per ``big_H_frame`` cut from a texture (plus Gaussian noise), as PNG;
    returns ``prev_H_k``."""
    big = texture(360, 600, seed=seed)
    rng = np.random.default_rng(seed)
    for k, H in enumerate(big_H_frames):
        f = cv2.warpPerspective(big, H, (AW, AH), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP).astype(np.float32)
        f = np.clip(np.round(f + rng.normal(0, noise, f.shape)), 0, 255).astype(np.uint8)
        cv2.imwrite(str(d / f"f{k:03d}.png"), f[:, :, ::-1])
    return [None] + [geo.compose(np.linalg.inv(big_H_frames[k - 1]), big_H_frames[k]) for k in range(1, len(big_H_frames))]


def chain_error(recs, big_H_frames):
    ref = recs[0]["reference"]
    return [geo.corner_error(np.array(r["H_to_reference"]), geo.compose(np.linalg.inv(big_H_frames[ref]),
                                                                        big_H_frames[r["frame"]]), AH, AW)
            for r in recs]


@pytest.mark.parametrize("refine", sq.ANCHOR_REFINES)
def test_fixed_camera_drift_stays_bounded_with_anchoring(tmp_path, refine):
    n = 12
    still = [np.array([[1, 0, 100], [0, 1, 80], [0, 0, 1.0]])] * n
    truth = write_frames(tmp_path, still, noise=2.0)
    chained = list(sq.run_sequence(BiasedLinks(truth, 0.3), tmp_path, anchor="chain", refine=refine))
    e = chain_error(chained, still)
    assert e[-1] == pytest.approx(0.3 * (n - 1), rel=0.02)  # the links' errors add up
    assert {r["anchor"] for r in chained[1:]} == {"chain"} and chained[1]["anchor_status"] == "off"
    recs = list(sq.run_sequence(BiasedLinks(truth, 0.3), tmp_path, refine=refine))
    assert max(chain_error(recs, still)) < 0.1
    assert recs[0]["anchor"] is None
    assert all(r["anchor"] == "reference" and r["anchor_frame"] == 0 and r["anchor_status"] == "ok" for r in recs[1:])
    # H_to_previous stays the link as measured.
    np.testing.assert_allclose(recs[5]["H_to_previous"], chained[5]["H_to_previous"], atol=1e-12)
    # refine none: nothing to anchor with, every frame chained.
    plain = list(sq.run_sequence(BiasedLinks(truth, 0.3), tmp_path, refine="none"))
    assert {r["anchor"] for r in plain[1:]} == {"chain"}
    np.testing.assert_allclose(plain[-1]["H_to_reference"], chained[-1]["H_to_reference"], atol=1e-12)


def test_anchoring_keeps_a_refinement_that_lowers_the_agreement_a_little(tmp_path, monkeypatch):
    # Under noise and JPEG blocks the agreement can peak a fraction of a pixel off the truth;
    # here it peaks where the biased links point, 0.3 px off.
    from ihn_cli.fullres import scoring

    n = 6
    still = [np.array([[1, 0, 100], [0, 1, 80], [0, 0, 1.0]])] * n
    truth = write_frames(tmp_path, still, noise=2.0)
    peak = np.array([[1, 0, 0.3], [0, 1, 0], [0, 0, 1.0]])
    monkeypatch.setattr(scoring, "cell_agreement",
                        lambda src, tgt, tgt_H_src, centres, patch: 1.0 - 1e-3 * geo.corner_error(
                            np.asarray(tgt_H_src), peak, AH, AW))
    recs = list(sq.run_sequence(BiasedLinks(truth, 0.3), tmp_path, refine="fullres"))
    assert [(r["anchor"], r["anchor_status"]) for r in recs[1:]] == [("reference", "ok")] * (n - 1)
    assert max(chain_error(recs, still)) < 0.1
    import ihn_cli.anchors as anchors

    monkeypatch.setattr(anchors, "ANCHOR_NCC_TOLERANCE", 0.0)
    recs = list(sq.run_sequence(BiasedLinks(truth, 0.3), tmp_path, refine="fullres"))
    assert (recs[1]["anchor"], recs[1]["anchor_status"]) == ("chain", "worse")


@pytest.mark.parametrize("refine", sq.ANCHOR_REFINES)
def test_key_frames_take_over_when_the_reference_is_out_of_reach(tmp_path, refine):
    n = 14  # 18 px per frame: frame 6 onwards overlaps frame 0 by less than half
    pans = [np.array([[1, 0, 60 + 18.0 * k], [0, 1, 80 + 1.0 * k], [0, 0, 1.0]]) for k in range(n)]
    truth = write_frames(tmp_path, pans)
    recs = list(sq.run_sequence(BiasedLinks(truth, 0.2), tmp_path, refine=refine))
    e = chain_error(recs, pans)
    # Chained, the last frame would be 2.6 px off; each key frame passes its own error on.
    assert max(e) < 0.25, e
    kinds = [r["anchor"] for r in recs[1:]]
    assert kinds[0] == "reference" and kinds[-1] == "keyframe" and "chain" not in kinds
    keys = [r["anchor_frame"] for r in recs[1:] if r["anchor"] == "keyframe"]
    assert keys == sorted(keys) and all(0 < k < r for k, r in zip(keys, [r["frame"] for r in recs[1:]
                                                                              if r["anchor"] == "keyframe"]))
    for r in recs[1:]:  # every anchor overlapped the frame enough, as placed
        a_H_k = geo.compose(np.linalg.inv(recs[r["anchor_frame"]]["H_to_reference"]), r["H_to_reference"])
        assert sq.overlap(a_H_k, (AW, AH), (AW, AH)) >= sq.MIN_ANCHOR_OVERLAP


@pytest.mark.parametrize("refine", sq.ANCHOR_REFINES)
def test_a_frame_that_does_not_match_stays_on_the_chain(tmp_path, refine):
    n = 8
    still = [np.array([[1, 0, 100], [0, 1, 80], [0, 0, 1.0]])] * n
    truth = write_frames(tmp_path, still)
    cv2.imwrite(str(tmp_path / "f004.png"), texture(AH, AW, seed=99))  # an unrelated frame
    recs = list(sq.run_sequence(BiasedLinks(truth, 0.2), tmp_path, refine=refine))
    assert recs[4]["anchor"] == "chain" and recs[4]["anchor_status"] in ("failed", "diverged", "worse")
    assert all(recs[k]["anchor"] == "reference" for k in (1, 2, 3, 5, 6, 7))
    assert max(chain_error(recs[5:], still)) < 0.1  # the frames after it are placed again


@pytest.mark.parametrize("refine", sq.ANCHOR_REFINES)
def test_middle_reference_anchoring(tmp_path, refine):
    n = 9
    pans = [np.array([[1, 0, 100 + 3.0 * k], [0, 1, 80 - 1.0 * k], [0, 0, 1.0]]) for k in range(n)]
    truth = write_frames(tmp_path, pans)
    recs = list(sq.run_sequence(BiasedLinks(truth, 0.3), tmp_path, reference="middle", refine=refine))
    assert recs[n // 2]["anchor"] is None and recs[0]["reference"] == n // 2
    assert all(r["anchor"] == "reference" for k, r in enumerate(recs) if k != n // 2)
    assert max(chain_error(recs, pans)) < 0.1
    with pytest.raises(InputError, match="unknown anchor"):
        list(sq.run_sequence(BiasedLinks(truth, 0.3), tmp_path, anchor="sometimes"))


def test_overlap():
    wh = (FW, FH)
    assert sq.overlap(np.eye(3), wh, wh) == pytest.approx(1.0)
    shift = np.array([[1, 0, (FW - 1) / 2], [0, 1, 0], [0, 0, 1.0]])
    assert sq.overlap(shift, wh, wh) == pytest.approx(0.5)
    assert sq.overlap(np.diag([-1.0, 1, 1]), wh, wh) == 0.0  # mirrored: not a placement


# ----------------------------------------------------------------------------------------------
# the benchmark's scripts: synthetic video with its truth, and the errors against it


def _script(name, *args):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, str(root / "scripts" / name), *map(str, args)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout, root


def test_make_sequence_truth_and_sequence_error(tmp_path):
    from pathlib import Path

    photo = Path(__file__).resolve().parents[1] / "examples" / "coffee_src.jpg"
    seq = tmp_path / "seq"
    _script("make_sequence.py", photo, seq, "--camera", "slow", "--frames", 5, "--size", "96x72", "--objects", 1,
            "--objects-from", photo.parent, "--seed", 1)
    truth = json.loads((seq / "truth.json").read_text())
    assert sorted(p.name for p in seq.glob("*.jpg")) == [f"{k:06d}.jpg" for k in range(5)]
    assert truth["size"] == [96, 72] and truth["camera"] == "slow" and truth["prev_H_frame"][0] is None
    ref_H = sq.chain_to_reference([None] + [np.array(H) for H in truth["prev_H_frame"][1:]], 0)
    np.testing.assert_allclose(ref_H[4], geo.normalize(np.array(truth["ref_H_frame"][4])), atol=1e-9)
    # The truth maps frame 4's pixels onto frame 0's: warped by it, frame 4 looks like frame 0.
    f0, f4 = (cv2.imread(str(seq / f"{k:06d}.jpg"), cv2.IMREAD_GRAYSCALE).astype(float) for k in (0, 4))
    warped = cv2.warpPerspective(f4, ref_H[4], (96, 72))
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(warped - f0)[inner].mean() < 0.6 * np.abs(f4 - f0)[inner].mean()

    # A track whose every link is the truth moved 0.5 px in x: each link 0.5 px off, the chain 2 px at the end.
    shift = np.array([[1, 0, 0.5], [0, 1, 0], [0, 0, 1.0]])
    links = [None] + [geo.compose(shift, np.array(H)) for H in truth["prev_H_frame"][1:]]
    chain = sq.chain_to_reference(links, 0)
    track = tmp_path / "track.ndjson"
    track.write_text("".join(json.dumps({"frame": k, "reference": 0, "anchor": None if k == 0 else "chain",
                                         "H_to_previous": None if k == 0 else links[k].tolist(),
                                         "H_to_reference": chain[k].tolist()}) + "\n" for k in range(5)))
    out, _ = _script("sequence_error.py", seq, track, "--json")
    res = [json.loads(line) for line in out.splitlines()]
    assert res[0]["links"] == 4 and res[0]["link"]["mean"] == pytest.approx(0.5, abs=1e-6)
    assert res[0]["drift"] == pytest.approx(2.0, rel=0.02) and res[0]["anchors"] == {"chain": 4}
    assert [f["link"] for f in res[0]["frames"]][:2] == [None, pytest.approx(0.5, abs=1e-6)]
    assert res[1]["drift"] == pytest.approx(res[0]["drift"], abs=1e-9)  # its links chained: the same here


@pytest.mark.parametrize("reference", sq.REFERENCES)
def test_frames_larger_than_max_side_are_aligned_on_working_copies(tmp_path, reference):
    # Frames twice the working size: aligned on copies of half their size, the records and the
    # stabilised frames in the frames' own pixels.
    big = [np.array([[1, 0, 100 + 3.0 * k], [0, 1, 80 + 2.0 * k], [0, 0, 1.0]]) for k in range(5)]
    src_dir = tmp_path / "big"
    src_dir.mkdir()
    tex = cv2.resize(texture(360, 600, seed=6), (1200, 720), interpolation=cv2.INTER_CUBIC)
    for k, H in enumerate(big):  # frame k's pixel x shows texture pixel H x; frames (2 AW) x (2 AH)
        f = cv2.warpPerspective(tex, H, (2 * AW, 2 * AH), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        cv2.imwrite(str(src_dir / f"f{k:03d}.png"), f[:, :, ::-1])
    frames = list(sq.read_frames(src_dir, max_side=AW))
    assert frames[0].wh == (AW, AH) and frames[0].full_wh == (2 * AW, 2 * AH) and frames[0].full.shape[:2] == (2 * AH, 2 * AW)
    assert next(sq.read_frames(src_dir, max_side=2 * AW)).full is None
    al = Aligner(Constant(np.eye(3)), dict(PRESETS["ihn-1s"]), device="cpu")
    out = tmp_path / "stable"
    recs = list(sq.run_sequence(al, src_dir, reference=reference, stabilized=out, max_side=AW, refine="ecc",
                                confidence="none"))
    ref = recs[0]["reference"]
    for r in recs:
        truth = geo.compose(np.linalg.inv(big[ref]), big[r["frame"]])
        assert r["size"] == [2 * AW, 2 * AH]
        assert geo.corner_error(np.array(r["H_to_reference"]), truth, 2 * AH, 2 * AW) < 0.3, r["frame"]
        assert cv2.imread(r["stabilized"]).shape == (2 * AH, 2 * AW, 3)
        if r["previous"] is not None:
            prev_truth = geo.compose(np.linalg.inv(big[r["previous"]]), big[r["frame"]])
            assert geo.corner_error(np.array(r["H_to_previous"]), prev_truth, 2 * AH, 2 * AW) < 0.3
