"""The Aligner: frames, batching, input kinds, masks, iterations, bad estimates, loading."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from ihn_cli import geometry as geo
from ihn_cli import weights as W
from ihn_cli.api import AlignResult, Aligner
from ihn_cli.errors import EstimateError, InputError, ModelError
from ihn_cli.model import PRESETS, build_model
from ihn_cli.pipeline import DEFAULT, NETWORK, Pipeline

S = 128
# A proper, clearly non-affine homography in the 128 x 128 model frame.
H_MODEL = geo.disp_to_H(np.array([[3.0, -2.0], [5.0, 4.0], [-6.0, 7.0], [2.0, -3.0]]), S, S).astype(np.float32)


class FixedH(nn.Module):
    """Stands in for the network: answers ``H`` (per batch item, NaN where asked) and records its calls."""

    def __init__(self, H=H_MODEL, nan_items=(), mask=False):
        super().__init__()
        self.H, self.nan_items, self.mask, self.calls = np.asarray(H, np.float32), set(nan_items), mask, []

    def forward(self, src, tgt, iters=6, scales=None):
        self.calls.append({"src": src.clone(), "tgt": tgt.clone(), "iters": iters, "scales": scales})
        B = src.shape[0]
        H = torch.as_tensor(self.H).expand(B, 3, 3).clone()
        for i in self.nan_items:
            if i < B:
                H[i] = float("nan")
        disp = torch.zeros(B, 4, 2)
        mask = torch.linspace(0, 1, 32 * 32).view(1, 1, 32, 32).expand(B, 1, 32, 32) if self.mask else None
        return {"H": H, "disp": disp, "disps": [disp] * iters, "mask": mask}


class Recorder(nn.Module):
    """Wraps a real model and keeps its last output."""

    def __init__(self, model):
        super().__init__()
        self.inner, self.out, self.n_calls = model, None, 0

    def forward(self, src, tgt, iters=6, scales=None):
        self.n_calls += 1
        self.out = self.inner(src, tgt, iters=iters, scales=scales)
        return self.out


def _real(name="ihn-1s", seed=0):
    torch.manual_seed(seed)
    return build_model(dict(PRESETS[name]))


def _img(h, w, seed, c=3, dtype=np.uint8):
    """A smooth random image (so that resizing does not alias it into noise)."""
    rng = np.random.default_rng(seed)
    small = rng.random((max(h // 16, 2), max(w // 16, 2), c)).astype(np.float32)
    big = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).reshape(h, w, c)
    big = np.clip(big, 0, 1)
    if dtype == np.uint8:
        return (big * 255).round().astype(np.uint8)
    return big.astype(dtype)


def _scale(w, h):
    """By hand: the pixel-centre map from a w x h image to the 128 x 128 frame."""
    sx, sy = S / w, S / h
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def real_aligner():
    return Aligner(_real(), dict(PRESETS["ihn-1s"]), name="ihn-1s", device="cpu", pipeline=NETWORK)


def test_model_frame_to_image_pixels():
    fake = FixedH()
    al = Aligner(fake, dict(PRESETS["ihn-1s"]), name="fake", device="cpu", pipeline=NETWORK)
    src = np.full((200, 300, 3), 64, np.uint8)  # 300 wide, 200 high
    tgt = np.full((400, 150), 65535 // 4, np.uint16)  # 150 wide, 400 high, gray 16-bit
    res = al.align(src, tgt)

    expected = np.linalg.inv(_scale(150, 400)) @ H_MODEL.astype(np.float64) @ _scale(300, 200)
    expected /= expected[2, 2]
    np.testing.assert_allclose(res.tgt_H_src, expected, rtol=1e-12, atol=1e-12)
    assert res.tgt_H_src.dtype == np.float64 and res.tgt_H_src[2, 2] == 1.0
    assert res.src_wh == (300, 200) and res.tgt_wh == (150, 400)

    # Corners: the source's pixel-centre corners, sent by hand through the same chain.
    c = np.array([[0, 0], [299, 0], [299, 199], [0, 199]], np.float64)
    ph = np.c_[c, np.ones(4)] @ expected.T
    np.testing.assert_allclose(res.corners, ph[:, :2] / ph[:, 2:], atol=1e-9)
    np.testing.assert_allclose(res.inverse @ res.tgt_H_src / (res.inverse @ res.tgt_H_src)[2, 2], np.eye(3),
                               atol=1e-12)

    # The network saw both images resized to 128 x 128 RGB float32 in [0, 1].
    call = fake.calls[-1]
    assert call["src"].shape == (1, 3, S, S) and call["tgt"].shape == (1, 3, S, S)
    assert call["src"].dtype == torch.float32
    torch.testing.assert_close(call["src"], torch.full_like(call["src"], 64 / 255))
    torch.testing.assert_close(call["tgt"], torch.full_like(call["tgt"], (65535 // 4) / 65535))


def test_resize_matches_opencv_pixels():
    # The preprocessing is cv2.resize, whose pixel-centre mapping is what frame_scale assumes:
    # a blob at source pixel p shows up at S_src @ p in the model frame.
    fake = FixedH()
    al = Aligner(fake, dict(PRESETS["ihn-1s"]), device="cpu", pipeline=NETWORK)
    src = np.zeros((256, 384), np.float32)
    cv2.circle(src, (300, 60), 12, 1.0, -1)
    al.align(src, src)
    seen = fake.calls[-1]["src"][0, 0].numpy()
    ys, xs = np.nonzero(seen > 0.0)
    wts = seen[ys, xs]
    centroid = np.array([(xs * wts).sum(), (ys * wts).sum()]) / wts.sum()
    np.testing.assert_allclose(centroid, (_scale(384, 256) @ [300, 60, 1])[:2], atol=0.05)


@pytest.mark.slow
def test_align_batch_equals_align(real_aligner):
    pairs = [(_img(200, 300, 1), _img(150, 400, 2)), (_img(128, 128, 3), _img(96, 160, 4)),
             (_img(300, 240, 5), _img(300, 240, 6))]
    one = [real_aligner.align(s, t, iters=3) for s, t in pairs]
    rec = Recorder(real_aligner.model)
    al = Aligner(rec, real_aligner.config, name="ihn-1s", device="cpu", pipeline=NETWORK)
    many = al.align_batch(pairs, iters=3, batch_size=2)
    assert rec.n_calls == 2  # one forward per chunk
    for a, b in zip(one, many):
        assert isinstance(b, AlignResult) and b.src_wh == a.src_wh and b.tgt_wh == a.tgt_wh
        np.testing.assert_allclose(b.tgt_H_src, a.tgt_H_src, rtol=1e-4, atol=1e-5)
        assert b.elapsed_ms > 0


@pytest.mark.slow
def test_gray_rgba_uint16_and_paths(real_aligner, tmp_path):
    rgb = _img(120, 160, 7)
    tgt = _img(100, 140, 8)
    ref = real_aligner.align(rgb, tgt, iters=2).tgt_H_src

    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 17, np.uint8)])
    u16 = rgb.astype(np.uint16) * 257  # the same intensities in 16 bits
    f32 = rgb.astype(np.float32) / 255
    for src in (rgba, u16, f32):
        np.testing.assert_allclose(real_aligner.align(src, tgt, iters=2).tgt_H_src, ref, rtol=1e-5, atol=1e-5)

    gray = rgb[..., 1]
    ref_gray = real_aligner.align(gray, tgt, iters=2).tgt_H_src
    np.testing.assert_allclose(real_aligner.align(np.dstack([gray] * 3), tgt, iters=2).tgt_H_src, ref_gray,
                               rtol=1e-6, atol=1e-6)

    # Paths give the same answer as the arrays (files are written BGR by OpenCV).
    ps, pt = tmp_path / "s.png", tmp_path / "t.png"
    cv2.imwrite(str(ps), rgb[..., ::-1])
    cv2.imwrite(str(pt), tgt[..., ::-1])
    np.testing.assert_allclose(real_aligner.align(ps, str(pt), iters=2).tgt_H_src, ref, rtol=1e-6, atol=1e-6)


def test_bad_inputs(real_aligner, tmp_path):
    good = _img(64, 64, 1)
    with pytest.raises(InputError, match="^source: "):
        real_aligner.align(np.zeros((8, 8, 5), np.uint8), good)
    with pytest.raises(InputError, match="too small"):
        real_aligner.align(good, np.zeros((1, 9), np.uint8))
    with pytest.raises(InputError, match="must be a path or a numpy array"):
        real_aligner.align([[1, 2]], good)
    with pytest.raises(InputError):
        real_aligner.align(tmp_path / "missing.png", good)
    with pytest.raises(InputError, match="^iters must be >= 1$"):
        real_aligner.align(good, good, iters=0)
    with pytest.raises(InputError, match="scales must be between 1 and 1"):
        real_aligner.align(good, good, scales=2)
    with pytest.raises(InputError, match="batch_size"):
        real_aligner.align_batch([(good, good)], batch_size=0)


@pytest.mark.slow
def test_mask_at_source_size():
    torch.manual_seed(0)
    cfg = dict(PRESETS["ihn-mov-1s"])
    al = Aligner(build_model(cfg), cfg, name="ihn-mov-1s", device="cpu")
    res = al.align(_img(90, 250, 1), _img(300, 200, 2), iters=2)
    assert res.mask.shape == (90, 250) and res.mask.dtype == np.float32
    assert res.mask.min() >= 0 and res.mask.max() <= 1
    # Non-mov models have none; resized mask is OpenCV's bilinear resize of the network's.
    fake = Aligner(FixedH(mask=True), cfg, device="cpu")
    m = fake.align(_img(90, 250, 1), _img(64, 64, 2)).mask
    want = cv2.resize(np.linspace(0, 1, 1024, dtype=np.float32).reshape(32, 32), (250, 90),
                      interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(m, want, atol=1e-6)
    assert Aligner(FixedH(), dict(PRESETS["ihn-1s"]), device="cpu").align(_img(64, 64, 1), _img(64, 64, 2)).mask is None


@pytest.mark.slow
def test_iters_respected(real_aligner):
    rec = Recorder(real_aligner.model)
    img = _img(64, 80, 3)
    al = Aligner(rec, real_aligner.config, device="cpu")
    assert al.align(img, img).iters == 6 and len(rec.out["disps"]) == 6  # the config's default
    assert al.align(img, img, iters=2).iters == 2 and len(rec.out["disps"]) == 2
    al3 = Aligner(rec, real_aligner.config, device="cpu", iters=3)
    res = al3.align(img, img)
    assert res.iters == 3 and len(rec.out["disps"]) == 3 and res.scales == 1
    with pytest.raises(InputError, match="iters must be >= 1"):
        Aligner(rec, real_aligner.config, device="cpu", iters=0)


@pytest.mark.slow
def test_two_scale_iters_and_scales():
    rec = Recorder(_real("ihn-2s"))
    al = Aligner(rec, dict(PRESETS["ihn-2s"]), device="cpu")
    img = _img(64, 64, 1)
    res = al.align(img, img, iters=1)
    assert res.scales == 2 and len(rec.out["disps"]) == 2
    res = al.align(img, img, iters=2, scales=1)
    assert res.scales == 1 and len(rec.out["disps"]) == 2


def test_non_finite_and_degenerate_estimates():
    img = _img(64, 64, 1)
    cfg = dict(PRESETS["ihn-1s"])
    # The network's answer alone: the default refinement's other candidates may answer instead (below).
    net_only = DEFAULT.with_(refine="ecc")
    with pytest.raises(EstimateError) as e:
        Aligner(FixedH(nan_items=[0]), cfg, name="m", device="cpu", pipeline=net_only).align(img, img)
    assert e.value.message == "the network's estimate has non-finite entries (NaN or inf)" and e.value.hint == "model 'm'"
    assert e.value.exit_code == 8
    flipped = np.array([[-1, 0, 127], [0, 1, 0], [0, 0, 1]], np.float32)  # a mirror image
    with pytest.raises(EstimateError, match=r"^the network's estimate is degenerate \(it flips the source over\)"):
        Aligner(FixedH(H=flipped), cfg, device="cpu", pipeline=net_only).align(img, img)
    # A corner pushed across the others (a bow-tie): only a homography whose horizon crosses the
    # image can do that, and so can a plain perspective that is too strong.
    bowtie = geo.disp_to_H(np.array([[0, 0], [0, 0], [-140.0, 0], [0, 0]]), S, S)
    beyond = np.array([[1, 0, 0], [0, 1, 0], [-0.01, 0, 1]], np.float32)
    for H in (bowtie, beyond):
        with pytest.raises(EstimateError, match="the horizon crosses the source image"):
            Aligner(FixedH(H=H), cfg, device="cpu", pipeline=net_only).align(img, img)
    # H is defined up to scale: -H is the same estimate.
    res = Aligner(FixedH(H=-H_MODEL), cfg, device="cpu", pipeline=net_only).align(img, img)
    np.testing.assert_allclose(res.tgt_H_src, Aligner(FixedH(), cfg, device="cpu", pipeline=net_only).align(img, img).tgt_H_src,
                               atol=1e-12)
    collapsed = np.array([[1e-4, 0, 60], [0, 1e-4, 60], [0, 0, 1]], np.float32)
    with pytest.raises(EstimateError, match="collapses to a point"):
        Aligner(FixedH(H=collapsed), cfg, device="cpu", pipeline=net_only).align(img, img)

    # In a batch: raise names the pair; "return" keeps the good ones.
    al = Aligner(FixedH(nan_items=[1]), cfg, device="cpu", pipeline=net_only)
    with pytest.raises(EstimateError) as e:
        al.align_batch([(img, img)] * 3)
    assert "pair 1" in e.value.hint
    out = al.align_batch([(img, img), (img, img), (np.zeros((3, 3, 7)), img)], on_error="return")
    assert isinstance(out[0], AlignResult) and isinstance(out[1], EstimateError) and isinstance(out[2], InputError)

    # With the default refinement, the other candidates answer where the network's answers are
    # unusable (every one of them here); the pair fails only where none does (two flat images).
    from test_refine import pair_with

    shift = np.array([[1, 0, 25.0], [0, 1, -15.0], [0, 0, 1]])  # beyond the search from the identity
    src, tgt = pair_with(shift, 96, 128, seed=3)
    res = Aligner(FixedH(nan_items=range(16)), cfg, device="cpu").align(src, tgt)
    assert res.refine_start.split("+")[0] in ("features", "features-dense") and res.passes == 0, res.refine_detail
    assert geo.corner_error(res.tgt_H_src, shift, 96, 128) < 0.1
    flat = np.full((96, 128, 3), 90, np.uint8)
    with pytest.raises(EstimateError, match="non-finite"):
        Aligner(FixedH(nan_items=range(16)), cfg, device="cpu").align(flat, flat)


def test_to_dict_is_json():
    al = Aligner(FixedH(), dict(PRESETS["ihn-1s"]), name="fake", device="cpu", pipeline=NETWORK)
    res = al.align(_img(200, 300, 1), _img(400, 150, 2))
    d = json.loads(json.dumps(res.to_dict()))
    assert set(d) == {"homography", "inverse", "corners", "model", "iters", "scales", "elapsed_ms", "source_size",
                      "target_size", "device", "precision", "precision_reason", "engine", "init", "passes", "refined",
                      "refine_status", "refine_start", "refine_detail", "refine_stats", "confidence", "status"}
    assert d["init"] == {"mode": "identity", "used": "identity", "inliers": None, "motion_px": None}
    assert d["refined"] is False and d["refine_status"] == "off" and d["refine_start"] is None
    assert d["confidence"] is None and d["status"] is None  # the network alone
    d = al.align(_img(200, 300, 1), _img(400, 150, 2), confidence="full").to_dict()
    assert set(d["confidence"]) == {"mode", "score", "evidence", "ncc", "ncc_highpass", "ncc_fine", "ncc_fine_peak",
                                    "ncc_fine_min", "ncc_fine_peak_min", "overlap", "fb_error_px"}
    assert d["confidence"]["mode"] == "full" and isinstance(d["confidence"]["fb_error_px"], float)
    assert d["source_size"] == [300, 200] and d["target_size"] == [150, 400]
    assert d["model"] == "fake" and d["device"] == "cpu" and d["precision"] == "fp32" and d["iters"] == 6
    np.testing.assert_allclose(d["homography"], res.tgt_H_src)
    np.testing.assert_allclose(d["corners"], res.corners)


@pytest.mark.slow
def test_device_and_precision(real_aligner):
    if not torch.cuda.is_available():
        with pytest.raises(ModelError, match="CUDA was requested but is not available"):
            Aligner(FixedH(), dict(PRESETS["ihn-1s"]), device="cuda")
    with pytest.raises(ModelError, match="unknown precision"):
        Aligner(FixedH(), dict(PRESETS["ihn-1s"]), device="cpu", precision="fp8")
    al = Aligner(real_aligner.model, real_aligner.config, device="cpu", precision="bf16")
    img, img2 = _img(100, 100, 1), _img(100, 100, 2)
    res = al.align(img, img2, iters=2, refine="none")
    assert res.precision == al.precision and np.all(np.isfinite(res.tgt_H_src))
    # bf16 answers near fp32 (a random network's small steps: within a pixel at the corners; the
    # network's answers: on unrelated images the refinement's candidates may each win by a hair).
    ref = real_aligner.align(img, img2, iters=2, refine="none")
    assert np.abs(res.corners - ref.corners).max() < 1.0


@pytest.mark.slow
def test_from_file_and_from_pretrained(tmp_path, monkeypatch):
    d = tmp_path / "weights"
    d.mkdir()
    (d / "registry.json").write_text(json.dumps({"models": {n: {"file": None, "sha256": None, "config": c}
                                                            for n, c in PRESETS.items()}}))
    monkeypatch.setenv("IHN_WEIGHTS_DIR", str(d))
    with pytest.raises(ModelError) as e:
        Aligner.from_pretrained("ihn-1s", device="cpu")
    assert e.value.message == "no trained weights for 'ihn-1s' yet"
    with pytest.raises(ModelError) as e:
        Aligner.from_pretrained("nope", device="cpu")
    assert e.value.message == "unknown model 'nope'"

    model = _real()
    sha = W.save_weights(d / "ihn-1s.pt", model, PRESETS["ihn-1s"], "ihn-1s", {"steps": 3})
    W.register("ihn-1s", file="ihn-1s.pt", sha256=sha, config=PRESETS["ihn-1s"])
    img, img2 = _img(80, 120, 1), _img(90, 110, 2)
    ref = Aligner(model, dict(PRESETS["ihn-1s"]), device="cpu", pipeline=NETWORK).align(img, img2, iters=2).tgt_H_src
    a = Aligner.from_pretrained("ihn-1s", device="cpu", iters=2, pipeline=NETWORK)
    b = Aligner.from_file(d / "ihn-1s.pt", device="cpu", pipeline=NETWORK)
    assert a.name == "ihn-1s" and a.info["sha256"] == sha and b.name == "ihn-1s" and b.info["meta"] == {"steps": 3}
    np.testing.assert_allclose(a.align(img, img2).tgt_H_src, ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(b.align(img, img2, iters=2).tgt_H_src, ref, rtol=1e-6, atol=1e-6)


def test_passes_compose_and_stop_when_the_agreement_drops():
    # The target is the source moved 6 px right; the stand-in network answers a 2 px step each
    # pass. Passes 1-3 reach 6 px; a 4th (8 px) lowers the NCC and is dropped.
    src = _img(128, 128, 5)
    step = np.array([[1, 0, 2.0], [0, 1, 0], [0, 0, 1]])
    tgt = cv2.warpAffine(src, np.float64([[1, 0, 6], [0, 1, 0]]), (128, 128), borderMode=cv2.BORDER_REFLECT)
    net = FixedH(step)
    al = Aligner(net, dict(PRESETS["ihn-1s"]), device="cpu", pipeline=NETWORK)
    one = al.align(src, tgt)
    assert one.passes == 1 and len(net.calls) == 1
    np.testing.assert_allclose(one.tgt_H_src[0, 2], 2.0, atol=1e-4)
    res = al.align(src, tgt, passes=5)
    assert res.passes == 3 and res.to_dict()["passes"] == 3
    assert len(net.calls) == 1 + 4  # pass 4 ran and was dropped, so pass 5 did not run
    np.testing.assert_allclose(res.tgt_H_src, [[1, 0, 6], [0, 1, 0], [0, 0, 1]], atol=1e-4)
    [batched] = al.align_batch([(src, tgt)], passes=5)
    np.testing.assert_allclose(batched.tgt_H_src, res.tgt_H_src, atol=1e-9)
    for bad in (0, 9, 2.5, True):
        with pytest.raises(InputError, match="passes"):
            al.align(src, tgt, passes=bad)


def test_default_pipeline_is_ihn_aligns():
    # One set of defaults: a library user gets what `ihn align` runs (two passes, the full-resolution
    # refinement, a confidence).
    from ihn_cli.cli.align import align as align_command
    from ihn_cli.pipeline import REFINES

    options = {p.name: p for p in align_command.params}
    assert {k: options[k].default for k in ("init", "passes", "refine", "confidence", "max_side")} == DEFAULT.as_dict()
    assert list(options["refine"].type.choices) == list(REFINES)  # a new mode reaches the CLI by itself

    src = _img(128, 128, 5)
    tgt = cv2.warpAffine(src, np.float64([[1, 0, 6], [0, 1, 0]]), (128, 128), borderMode=cv2.BORDER_REFLECT)
    net = FixedH(np.array([[1, 0, 2.0], [0, 1, 0], [0, 0, 1]]))
    al = Aligner(net, dict(PRESETS["ihn-1s"]), device="cpu")
    assert al.pipeline == DEFAULT
    res = al.align(src, tgt)
    assert len(net.calls) == DEFAULT.passes and res.passes == 2
    assert res.refine_status != "off" and res.confidence is not None and res.confidence.mode == "fast"
    # The refinement finishes what two 2 px passes started: the 6 px shift (on an image this smooth
    # the full-resolution stage's cells pin it to about 0.1 px).
    np.testing.assert_allclose(res.tgt_H_src, [[1, 0, 6], [0, 1, 0], [0, 0, 1]], atol=0.2)
    # Steps given to align override the aligner's pipeline; the aligner's own can be set once.
    net.calls.clear()
    assert al.align(src, tgt, passes=1, refine="none").refine_status == "off" and len(net.calls) == 1
    custom = Aligner(net, dict(PRESETS["ihn-1s"]), device="cpu", pipeline=DEFAULT.with_(confidence="none"))
    assert custom.align(src, tgt).confidence is None
    with pytest.raises(InputError, match="unknown refine 'fast'"):
        Pipeline(refine="fast")
    with pytest.raises(InputError, match="pipeline must be"):
        Aligner(net, dict(PRESETS["ihn-1s"]), device="cpu", pipeline={"passes": 1})


def test_a_refine_mode_is_one_entry_of_the_registry(monkeypatch):
    from ihn_cli import pipeline
    from ihn_cli.refine import RefineResult

    seen = []

    def nudge(src_gray, tgt_gray, tgt_H_src, *, src_mask=None, network=None):
        seen.append((src_gray.shape, tgt_gray.shape, src_mask))
        # One more network pass from an estimate (an identity network here): the estimate itself.
        start = geo.compose(np.array([[1, 0, 3.0], [0, 1, -2.0], [0, 0, 1]]), tgt_H_src)
        [again] = network([start])
        np.testing.assert_allclose(again, geo.normalize(start), atol=1e-9)
        H = geo.compose(np.array([[1, 0, 0.5], [0, 1, 0], [0, 0, 1]]), tgt_H_src)
        return RefineResult(H, True, "ok", "moved half a pixel")

    monkeypatch.setitem(pipeline.REFINES, "nudge", nudge)
    al = Aligner(FixedH(np.eye(3)), dict(PRESETS["ihn-1s"]), device="cpu", pipeline=NETWORK)
    res = al.align(_img(40, 60, 1), _img(50, 70, 2), refine="nudge")
    assert seen == [((40, 60), (50, 70), None)] and res.refined and res.refine_status == "ok"
    assert res.tgt_H_src[0, 2] == pytest.approx(0.5 + al.align(_img(40, 60, 1), _img(50, 70, 2)).tgt_H_src[0, 2])
    assert Pipeline(refine="nudge").describe() == "2 passes + nudge"
    assert NETWORK.describe() == "1 pass" and DEFAULT.describe() == "2 passes + best"
    assert Pipeline(init="auto", passes=1, refine="none").describe() == "auto start + 1 pass"
    assert DEFAULT.with_(passes=None, refine="none") == Pipeline(refine="none")  # None keeps a step
