"""ONNX export: the exported graph's forward equals the torch path; ``ihn export`` writes a graph
that onnxruntime runs with the torch model's answers, at any batch size."""

from __future__ import annotations

import json
from unittest import mock

import numpy as np
import pytest
import torch

from cli_support import ihn, make_weights, tiny_config
from ihn_cli.model import build_model


def _moving(preset: str, seed: int = 0):
    """A tiny random model whose heads are large enough that the iterations move the corners."""
    torch.manual_seed(seed)
    model = build_model(tiny_config(preset)).eval()
    for est in (model.est1, model.est2):
        if est is not None:
            torch.nn.init.normal_(est.gma.head.weight, std=0.05)
    return model


@pytest.mark.parametrize("preset", ["ihn-1s", "ihn-2s", "ihn-mov-2s"])
def test_the_exported_forward_equals_the_torch_path(preset):
    # The branches taken while exporting (concatenation instead of in-place writes, max_pool2d,
    # instance_norm, avg_pool2d, the blend without lerp, the reference band volume), run eagerly.
    model = _moving(preset)
    src, tgt = torch.rand(3, 3, 64, 64), torch.rand(3, 3, 64, 64)
    with torch.inference_mode():
        ref = model(src, tgt, iters=3)
        with mock.patch("torch.compiler.is_exporting", return_value=True):
            exp = model(src, tgt, iters=3)
    assert ref["disp"].abs().max() > 0.2  # the iterations moved: the lookups were exercised
    torch.testing.assert_close(exp["disp"], ref["disp"], atol=1e-4, rtol=0)
    torch.testing.assert_close(exp["H"], ref["H"], atol=1e-5, rtol=1e-5)
    if ref["mask"] is not None:
        torch.testing.assert_close(exp["mask"], ref["mask"], atol=1e-5, rtol=0)


@pytest.mark.parametrize("size, band", [(11, 0), (12, 8)])
def test_the_graph_volumes_and_lookup_equal_the_eager_ones(size, band):
    # Positions well off the maps and regions: the graph form masks the taps the eager one reads
    # from a zero ring. 12 px is not a whole number of 8 px tiles (the band pads to them).
    from ihn_cli.model.corr import BandCorrVolume, CorrVolume

    torch.manual_seed(0)
    fs, ft = torch.randn(2, 8, size, size), torch.randn(2, 8, size, size)
    coords = torch.rand(2, 2, size, size) * (size + 12) - 6
    make = (lambda: BandCorrVolume(fs, ft, radius=2, margin=band, tile=8)) if band else (lambda: CorrVolume(fs, ft, 2))
    with torch.inference_mode():
        ref = make().lookup(coords)
        with mock.patch("torch.compiler.is_exporting", return_value=True):
            got = make().lookup(coords)
    assert (ref == 0).float().mean() > 0.1 and ref.abs().max() > 0  # windows off the maps, and on them
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_ihn_export_writes_a_graph_that_gives_the_torch_answers(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    from ihn_cli.engine import OnnxEngine
    from ihn_cli.export import read_metadata
    from ihn_cli.torch_engine import TorchEngine
    from ihn_cli.weights import load_weights, tensors_sha256

    # The largest graph kind (two scales, band volume, mask), one iteration to keep the export short.
    torch.manual_seed(0)
    weights = tmp_path / "w.pt"
    sha = make_weights(weights, preset="ihn-mov-2s", name="tiny-mov-2s")
    out = tmp_path / "m.onnx"
    r = ihn(["export", "--weights", str(weights), "--iters", "1", "-o", str(out)])
    assert r.exit_code == 0, r.stderr
    rec = json.loads(r.stdout)
    assert rec["output"] == str(out) and rec["ihn_source_sha256"] == sha and rec["ihn_iters"] == "1"
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))
    meta = read_metadata(out)
    assert meta["ihn_name"] == "tiny-mov-2s" and meta["ihn_iters"] == 1 and meta["ihn_scales"] == 2
    model, info = load_weights(weights)
    assert meta["ihn_config"] == info["config"]
    # The graph carries the weights, stored as float16: the torch engine's model from it is the
    # weights file's, each tensor exactly or rounded to float16 (the large ones).
    from_graph, graph_info = load_weights(out, expected_sha256=rec["sha256"])
    a, b = model.state_dict(), from_graph.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k].half().float() if a[k].numel() >= 64 else a[k], b[k]) for k in a)
    assert rec["ihn_tensors_sha256"] == graph_info["tensors_sha256"] == tensors_sha256(b) != info["tensors_sha256"]
    assert "ihn_state" not in rec  # the long list stays in the file

    onnx_engine = OnnxEngine(out, expected_sha256=rec["sha256"])
    torch_engine = TorchEngine(from_graph, info["config"], device="cpu", precision="fp32")
    rng = np.random.default_rng(0)
    for batch in (1, 5):  # dynamic batch, and more than one chunk
        src = rng.random((batch, 3, 64, 64), dtype=np.float32)
        tgt = np.roll(src, 2, axis=3)
        H_onnx, mask_onnx = onnx_engine.run(src, tgt, 1, 2)
        H_torch, mask_torch = torch_engine.run(src, tgt, 1, 2)
        np.testing.assert_allclose(H_onnx, H_torch, atol=1e-4, rtol=1e-4)
        assert mask_onnx.shape == mask_torch.shape == (batch, 32, 32)
        np.testing.assert_allclose(mask_onnx, mask_torch, atol=1e-4)


@pytest.mark.slow
def test_the_graph_with_float16_weights_runs_as_the_float32_graph_at_half_the_size(tmp_path):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    import onnxruntime as ort

    from ihn_cli.export import export_onnx
    from ihn_cli.graphweights import store_float16

    model = _moving("ihn-1s")
    fp32 = tmp_path / "fp32.onnx"
    export_onnx(model, tiny_config("ihn-1s"), fp32, name="tiny-1s", iters=2, float16_weights=False)
    proto = onnx.load(str(fp32))
    store_float16(proto, model.state_dict())  # what export_onnx ends with by default
    half = tmp_path / "half.onnx"
    half.write_bytes(proto.SerializeToString())
    assert half.stat().st_size < 0.6 * fp32.stat().st_size
    rng = np.random.default_rng(0)
    src = rng.random((4, 3, 64, 64), dtype=np.float32)
    feeds = {"src": src, "tgt": np.roll(src, 3, axis=3)}
    H32, H16 = (ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
                for p in (fp32, half))
    corners = np.array([[0, 0, 1], [63, 0, 1], [63, 63, 1], [0, 63, 1]], np.float64)

    def moved(H):
        p = np.einsum("kj,bij->bki", corners, H.astype(np.float64))
        return p[..., :2] / p[..., 2:] - corners[:, :2]

    assert np.abs(moved(H32)).mean() > 0.2  # the network moved the corners
    assert 0 < np.abs(moved(H16) - moved(H32)).max() < 0.01  # px: rounded weights, float32 arithmetic


def test_ihn_export_usage_errors(tmp_path):
    weights = tmp_path / "w.pt"
    make_weights(weights)
    r = ihn(["export", "--weights", str(weights), "-o", str(tmp_path / "m.txt")])
    assert (r.exit_code, r.stdout) == (2, "") and "must end in .onnx" in r.stderr
    r = ihn(["export", "ihn-1s", "--weights", str(weights), "-o", str(tmp_path / "m.onnx")])
    assert r.exit_code == 2 and "give the model once" in r.stderr
    r = ihn(["export", "--weights", str(weights), "-o", str(tmp_path / "missing" / "m.onnx")])
    assert (r.exit_code, r.stdout) == (4, "") and r.stderr.startswith("Error: ")
    assert not (tmp_path / "missing").exists()
