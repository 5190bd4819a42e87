"""Confidence: forward-backward error, ncc, overlap, the evidence and its score, the Aligner's modes, --min-confidence."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest
import torch
from cli_support import ihn, make_pair, make_weights
from torch import nn

from ihn_cli import confidence as conf
from ihn_cli import geometry as geo
from ihn_cli.api import Aligner
from ihn_cli.model import PRESETS
from ihn_cli.pipeline import NETWORK
from test_refine import pair_with, texture

W, H = 160, 120
H_TRUE = geo.disp_to_H(np.array([[4.0, -3.0], [-5.0, 2.0], [3.0, 6.0], [-2.0, -4.0]]), H, W)


def T(dx, dy=0.0):
    return np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1.0]])


def test_fb_error():
    assert conf.fb_error(H_TRUE, geo.invert(H_TRUE), (W, H)) == pytest.approx(0.0, abs=1e-9)
    # The backward estimate off by a 2 px translation: every target corner comes back 2 px away.
    assert conf.fb_error(H_TRUE, geo.invert(H_TRUE) @ T(2.0), (W, H)) == pytest.approx(2.0, abs=1e-9)
    # In target pixels: 1.5 px off in the source, seen through a scale of 2, is 3 px in the target.
    S2 = np.diag([2.0, 2.0, 1.0])
    assert conf.fb_error(S2, T(1.5) @ np.linalg.inv(S2), (2 * W, 2 * H)) == pytest.approx(3.0, abs=1e-9)
    assert conf.fb_error(np.zeros((3, 3)), np.eye(3), (W, H)) == float("inf")


def test_ncc_aligned_misaligned_unrelated_and_overlap():
    src, tgt = pair_with(H_TRUE, H, W)
    value, overlap = conf.ncc(src, tgt, H_TRUE)
    assert value > 0.98 and 0.8 < overlap <= 1.0
    off, _ = conf.ncc(src, tgt, H_TRUE @ T(6.0, -4.0))
    assert off < 0.6
    other = texture(H, W, seed=9)
    assert abs(conf.ncc(src, other, H_TRUE)[0]) < 0.1
    # Brightness and contrast do not matter.
    dim = (tgt.astype(np.float32) * 0.5 + 20).astype(np.uint8)
    assert conf.ncc(src, dim, H_TRUE)[0] > 0.97
    # Overlap: the identity on equal sizes covers everything; half the width shifted out, half.
    assert conf.ncc(tgt, tgt, np.eye(3)) == (pytest.approx(1.0), 1.0)
    assert conf.ncc(tgt, tgt, T(W / 2))[1] == pytest.approx(0.5, abs=0.01)
    assert conf.ncc(tgt, tgt, T(10 * W))[1] == 0.0 and conf.ncc(tgt, tgt, T(10 * W))[0] == 0.0
    flat = np.full((H, W), 77, np.uint8)
    assert conf.ncc(flat, tgt, np.eye(3))[0] == 0.0


def logistic(evidence, f):
    c = conf.CALIBRATION[evidence]
    return 1 / (1 + np.exp(-(c[0] + np.dot(c[1:], f))))


# The evidence of a well supported full-resolution answer, as the refinement reports it.
SUPPORTED = {"status": "ok", "patches": 60, "inliers": 58, "inlier_fraction": 58 / 60, "residual_px": 0.08}


def test_assess_photometric_evidence():
    src, tgt = pair_with(H_TRUE, H, W)
    good = conf.assess(src, tgt, H_TRUE, "fast")
    off1 = conf.assess(src, tgt, H_TRUE @ T(1.5, -1.0), "fast")
    bad = conf.assess(src, tgt, H_TRUE @ T(6.0, -4.0), "fast")
    other = conf.assess(texture(H, W, seed=9), tgt, H_TRUE, "fast")
    assert good.mode == "fast" and good.evidence == "photometric" and good.fb_error_px is None
    assert good.score > 0.9 and bad.score < 0.1 and other.score < 0.1 and off1.score < good.score
    assert good.ncc_highpass > 0.9 and bad.ncc_highpass < 0.2
    # On the peak: moving the answer by a pixel lowers the fine ncc; a pixel or more off, it does not.
    assert good.ncc_fine > 0.8 and good.ncc_fine_peak > 0.05 and bad.ncc_fine_peak < 0.05
    assert good.ncc_fine_min <= good.ncc_fine and good.ncc_fine_peak_min <= good.ncc_fine_peak + 1e-12
    m = good.to_dict()
    assert conf.features(m, "photometric") == [good.ncc_highpass, good.ncc_fine_peak, good.ncc_fine_peak_min]
    assert good.score == pytest.approx(logistic("photometric", conf.features(m, "photometric")))
    assert conf.score({**m, "overlap": conf.MIN_OVERLAP / 2}, "photometric") == 0.0
    # A refinement that was refused leaves the earlier answer: its statistics are not evidence for it.
    refused = conf.assess(src, tgt, H_TRUE @ T(6.0, -4.0), "fast", refine={**SUPPORTED, "status": "worse"})
    assert refused.evidence == "photometric" and refused.score == pytest.approx(bad.score)
    assert conf.assess(src, tgt, H_TRUE, "none") is None
    d = json.loads(json.dumps(good.to_dict()))
    assert list(d) == ["mode", "score", "evidence", "ncc", "ncc_highpass", "ncc_fine", "ncc_fine_peak", "ncc_fine_min",
                       "ncc_fine_peak_min", "overlap", "fb_error_px"]


def test_assess_fullres_evidence_measures_only_what_it_scores():
    src, tgt = pair_with(H_TRUE, H, W)
    c = conf.assess(src, tgt, H_TRUE, "fast", refine=SUPPORTED)
    assert c.evidence == "fullres" and c.score > 0.9
    assert c.ncc_fine is None and c.ncc_fine_peak is None and c.ncc_fine_peak_min is None  # not needed: not computed
    assert c.score == pytest.approx(logistic("fullres", conf.features({**SUPPORTED, **c.to_dict()}, "fullres")))
    # The forward-backward error is reported in full mode, and does not change the score.
    full = conf.assess(src, tgt, H_TRUE, "full", src_H_tgt=geo.invert(H_TRUE) @ T(2.0), refine=SUPPORTED)
    assert full.fb_error_px == pytest.approx(2.0, abs=1e-6) and full.score == pytest.approx(c.score)
    assert conf.assess(src, tgt, H_TRUE, "full", src_H_tgt=None, refine=SUPPORTED).fb_error_px is None


@pytest.mark.parametrize("evidence", conf.EVIDENCE)
def test_score_is_monotone_in_the_evidence(evidence):
    """Each feature moved towards a better answer never lowers the score (the shipped coefficients)."""
    if evidence == "fullres":
        base = {"ncc_highpass": 0.6, "overlap": 0.9, **SUPPORTED, "residual_px": 0.4, "inlier_fraction": 0.6,
                "inliers": 20}
        better = {"ncc_highpass": 0.95, "residual_px": 0.05, "inlier_fraction": 1.0, "inliers": 150}
    else:
        base = {"ncc_highpass": 0.5, "ncc_fine_peak": 0.0, "ncc_fine_peak_min": -0.05, "overlap": 0.9}
        better = {"ncc_highpass": 0.95, "ncc_fine_peak": 0.3, "ncc_fine_peak_min": 0.2}
    for name, target in better.items():
        steps = np.linspace(base[name], target, 6)
        scores = [conf.score({**base, name: v}, evidence) for v in steps]
        assert all(b >= a for a, b in zip(scores, scores[1:])), (name, scores)
    assert conf.score({**base, **better}, evidence) > conf.score(base, evidence)


def test_refinement_and_confidence_on_a_subpixel_and_an_unrelated_pair():
    """The stage's own statistics as evidence: a correct subpixel answer scores high, unrelated images low."""
    from ihn_cli import fullres as fr
    from test_refine import moved

    Wf, Hf = 320, 240
    Hf_true = geo.disp_to_H(np.array([[9.0, -6.0], [-10.0, 5.0], [7.0, 12.0], [-5.0, -8.0]]), Hf, Wf)
    src, tgt = pair_with(Hf_true, Hf, Wf, seed=2)
    res = fr.refine_fullres(src, tgt, moved(Hf_true, 3.0, Wf, Hf))
    assert res.status == "ok" and geo.corner_error(res.tgt_H_src, Hf_true, Hf, Wf) < 0.2
    good = conf.assess(src, tgt, res.tgt_H_src, refine={"status": res.status, **res.stats()})
    assert good.evidence == "fullres" and good.score > 0.9
    other = texture(Hf, Wf, seed=6)
    res = fr.refine_fullres(src, other, moved(Hf_true, 2.0, Wf, Hf))
    bad = conf.assess(src, other, res.tgt_H_src, refine={"status": res.status, **res.stats()})
    assert res.status != "ok" and bad.evidence == "photometric" and bad.score < 0.05


class TwoWay(nn.Module):
    """Answers ``H`` for even batch items and ``H^-1`` for odd ones (a perfectly consistent network)."""

    def __init__(self, H):
        super().__init__()
        self.H = torch.as_tensor(np.asarray(H, np.float32))
        self.Hi = torch.as_tensor(np.linalg.inv(H).astype(np.float32))
        self.batches = []

    def forward(self, src, tgt, iters=6, scales=None):
        B = src.shape[0]
        self.batches.append(B)
        out = torch.stack([self.H if k % 2 == 0 else self.Hi for k in range(B)])
        return {"H": out, "disp": torch.zeros(B, 4, 2), "disps": [], "mask": None}


def test_full_confidence_runs_both_directions_in_one_forward():
    Hm = geo.disp_to_H(np.array([[3.0, -2.0], [5.0, 4.0], [-6.0, 7.0], [2.0, -3.0]]), 128, 128)
    net = TwoWay(Hm)
    al = Aligner(net, dict(PRESETS["ihn-1s"]), device="cpu", pipeline=NETWORK)
    src, tgt = texture(H, W, 1), texture(H, W, 2)
    res = al.align(src, tgt, confidence="full")
    assert net.batches == [2]  # one forward, both directions
    assert res.confidence.mode == "full" and res.confidence.fb_error_px == pytest.approx(0.0, abs=1e-3)
    al.align_batch([(src, tgt)] * 3, confidence="full", batch_size=3)
    assert net.batches[-2:] == [4, 2]  # 6 directions in one batch, fed to the CPU network 4 at a time
    res = al.align(src, tgt, confidence="fast")
    assert net.batches[-1] == 1 and res.confidence.fb_error_px is None
    assert al.align(src, tgt, confidence="none").confidence is None


# ----------------------------------------------------------------------------------------------
# CLI


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("w") / "tiny.pt"
    make_weights(path, "ihn-1s", name="tiny-1s")
    return str(path)


@pytest.fixture()
def pair(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    make_pair(tmp_path)
    return "a.png", "b.png"


def test_cli_min_confidence_exits_9_and_writes_nothing(pair, weights, tmp_path):
    # The tiny random-init network alone is pixels off: a minimum of 0.999 fails.
    r = ihn(["align", *pair, "--weights", weights, "--iters", 2, "-o", "w.png", "--overlay", "o.png",
             "--refine", "none", "--passes", "1", "--min-confidence", "0.999"])
    assert r.exit_code == 9
    assert re.fullmatch(r"Error: confidence \d\.\d{3} is below --min-confidence 0\.999 \(no output written\)\n",
                        r.stderr), r.stderr
    assert r.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "b.png"]  # no output, no temporary file
    # A minimum of 0 always passes and the file is written.
    r = ihn(["align", *pair, "--weights", weights, "--iters", 2, "-o", "w.png", "--min-confidence", "0"])
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "w.png").exists()
    r = ihn(["align", *pair, "--weights", weights, "--confidence", "none", "--min-confidence", "0.5"])
    assert r.exit_code == 2 and "--min-confidence needs a confidence" in r.stderr


def test_cli_json_has_the_new_fields(pair, weights):
    r = ihn(["align", *pair, "--weights", weights, "--iters", 2, "--refine", "ecc", "--confidence", "full",
             "--init", "auto"])
    assert r.exit_code == 0, r.stderr
    rec = json.loads(r.stdout)
    assert rec["init"]["mode"] == "auto" and rec["init"]["used"] in ("identity", "features")
    assert isinstance(rec["refined"], bool) and rec["refine_status"] in ("ok", "failed", "diverged", "worse")
    c = rec["confidence"]
    assert c["mode"] == "full" and 0.0 <= c["score"] <= 1.0 and isinstance(c["fb_error_px"], float)
    assert -1.0 <= c["ncc"] <= 1.0 and 0.0 <= c["overlap"] <= 1.0
    r = ihn(["align", *pair, "--weights", weights, "--iters", 2, "--confidence", "none", "--refine", "none"])
    rec = json.loads(r.stdout)
    assert rec["confidence"] is None and rec["refine_status"] == "off" and rec["refined"] is False
    r = ihn(["align", *pair, "--weights", weights, "--iters", 2, "--format", "text", "--confidence", "full"])
    assert r.exit_code == 0 and re.search(r"^confidence  \d\.\d{3} \(ncc ", r.stdout, re.M)


def test_cli_batch_low_confidence_is_that_pair_error(pair, weights, tmp_path):
    with open("pairs.tsv", "w") as f:
        f.write("a.png\tb.png\tw1.png\nb.png\ta.png\tw2.png\n")
    r = ihn(["align", "--batch", "pairs.tsv", "--weights", weights, "--iters", 2, "--refine", "none", "--passes", "1",
             "--min-confidence", "0.999"])
    assert r.exit_code == 1
    assert r.stderr == 'Error: 2 of 2 pairs failed (see their "error" fields)\n'
    recs = [json.loads(line) for line in r.stdout.splitlines()]
    assert [rec["line"] for rec in recs] == [1, 2]
    for rec in recs:
        assert re.fullmatch(r"confidence \d\.\d{3} is below --min-confidence 0\.999 \(no output written\)",
                            rec["error"])
    assert not (tmp_path / "w1.png").exists() and not (tmp_path / "w2.png").exists()
    r = ihn(["align", "--batch", "pairs.tsv", "--weights", weights, "--iters", 2, "--min-confidence", "0"])
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "w1.png").exists() and (tmp_path / "w2.png").exists()


@pytest.mark.parametrize("seed", [0, 2])
def test_a_wrong_answer_on_a_wide_pair_is_not_ok(seed):
    """Two viewpoints (zoom, rotation, tilt; the wide protocol's lighting and camera): the truth is
    ``ok``; an answer a few pixels off, turned half a turn, or the identity is not, whatever the
    refinement said (a refused refinement leaves the images' agreement as the evidence)."""
    from ihn_cli.evaluate import wide_protocol as wp
    from ihn_cli.evaluate.pairs import random_texture

    src, tgt, H_gt, _, _ = wp.make_wide_pair(random_texture(240, 320, seed=seed), np.random.default_rng(seed))
    src, tgt = (cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) for a in (src, tgt))
    w, h = tgt.shape[1], tgt.shape[0]
    half_turn = T((w - 1) / 2, (h - 1) / 2) @ np.diag([-1.0, -1.0, 1.0]) @ T(-(w - 1) / 2, -(h - 1) / 2)
    assert conf.status(conf.assess(src, tgt, H_gt, "fast").score) == "ok"
    refused = {"status": "failed", "patches": 40, "inliers": 0, "inlier_fraction": 0.0, "residual_px": None}
    for wrong in (T(4.0, -3.0) @ H_gt, half_turn @ H_gt, np.eye(3)):
        for refine in (None, refused):
            c = conf.assess(src, tgt, wrong, "fast", refine=refine)
            assert c.evidence == "photometric" and conf.status(c.score) != "ok", c
