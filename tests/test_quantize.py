"""int8 graphs: a tiny graph quantized runs with answers close to fp32's; ``--precision int8`` and
``auto`` pick the int8 graph only on a CPU that runs it faster, else fp32 with one warning."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest

from cli_support import ihn, make_weights, textured, tiny_config
from ihn_cli.host import Host
from ihn_cli.quantize import choose_graph, int8_speed

AVX2 = Host(cpu_flags=frozenset({"sse2", "avx", "avx2", "fma"}), runtimes=frozenset({"onnxruntime"}))
OLD = Host(cpu_flags=frozenset({"sse2", "sse4_2"}), runtimes=frozenset({"onnxruntime"}))
BF16 = Host(cpu_flags=frozenset({"avx2", "avx512f", "avx512_vnni", "avx512_bf16"}), runtimes=frozenset({"onnxruntime"}))


@pytest.mark.slow
def test_a_quantized_tiny_graph_runs_close_to_fp32(tmp_path):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    import torch

    from ihn_cli.engine import OnnxEngine
    from ihn_cli.model import build_model
    from ihn_cli.quantize import image_convs
    from ihn_cli.torch_engine import TorchEngine
    from ihn_cli.weights import save_weights

    config = tiny_config("ihn-1s")
    torch.manual_seed(0)
    model = build_model(config).eval()
    torch.nn.init.normal_(model.est1.gma.head.weight, std=0.05)  # iterations that move the corners
    save_weights(tmp_path / "w.pt", model, config, "tiny-1s")
    photos = tmp_path / "photos"
    photos.mkdir()
    for k in range(3):
        cv2.imwrite(str(photos / f"{k}.png"), textured(k, 320, 240))
    out = tmp_path / "int8.onnx"
    r = ihn(["export", "--weights", str(tmp_path / "w.pt"), "--iters", "2", "--precision", "int8",
             "--calibration", str(photos), "--calibration-pairs", "6", "-o", str(out)])
    assert r.exit_code == 0, r.stderr
    meta = json.loads(r.stdout)
    assert meta["ihn_precision"] == "int8" and json.loads(meta["ihn_int8_recipe"])["pairs"] == 6
    assert "ihn_state" not in meta and "ihn_tensors_sha256" not in meta  # quantized tensors are not the model's
    assert sorted(p.name for p in tmp_path.iterdir()) == ["int8.onnx", "photos", "w.pt"]  # no temporary left

    graph = onnx.load(str(out))
    ops = [n.op_type for n in graph.graph.node]
    assert "DequantizeLinear" in ops and "QuantizeLinear" in ops
    dequantized = {n.output[0] for n in graph.graph.node if n.op_type == "DequantizeLinear"}
    stem = [n for n in graph.graph.node if n.name in image_convs(graph)]
    assert stem and all(n.input[0] not in dequantized for n in stem)  # the image convolution stays fp32

    a, b = TorchEngine(model, config, device="cpu", precision="fp32"), OnnxEngine(out)
    assert b.precision == "int8"
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.random((64, 70, 3), dtype=np.float32), (0, 0), 2.0).transpose(2, 0, 1)
    src, tgt = img[None, :, :, :64], img[None, :, :, 4:68]
    H_a, _ = a.run(src, tgt, 2, 1)
    H_b, _ = b.run(src, tgt, 2, 1)
    corners = np.array([[0, 0, 1], [63, 0, 1], [63, 63, 1], [0, 63, 1]], np.float64)

    def moved(H):
        p = corners @ H[0].T
        return p[:, :2] / p[:, 2:] - corners[:, :2]

    assert np.abs(moved(H_a)).mean() > 0.2  # the network moved the corners
    assert np.abs(moved(H_b) - moved(H_a)).max() < 0.25 * np.abs(moved(H_a)).mean() + 0.05


def test_int8_speed_reads_the_cpu_flags():
    assert int8_speed(AVX2)[0] and int8_speed(BF16)[0]
    faster, why = int8_speed(OLD)
    assert not faster and "avx2" in why
    assert not int8_speed(Host(cpu_flags=None))[0]


@pytest.fixture()
def int8_registry(tmp_path, monkeypatch):
    """A weights folder whose tiny-1s has an fp32 and an int8 graph (placeholder files: nothing runs them)."""
    d = tmp_path / "weights"
    d.mkdir()
    sha = "a" * 64
    for f in ("m.onnx", "m-int8.onnx"):
        (d / f).write_bytes(b"graph")
    entry = {"file": "m.pt", "sha256": sha, "config": tiny_config("ihn-1s"),
             "onnx": {"file": "m.onnx", "sha256": "b" * 64, "source_sha256": sha, "iters": 2},
             "onnx_int8": {"file": "m-int8.onnx", "sha256": "c" * 64, "source_sha256": sha, "iters": 2, "auto": True}}
    (d / "registry.json").write_text(json.dumps({"models": {"tiny-1s": entry}}))
    monkeypatch.setenv("IHN_WEIGHTS_DIR", str(d))
    return d


def test_int8_asked_for_runs_the_int8_graph_where_the_cpu_is_faster(int8_registry, caplog):
    with caplog.at_level(logging.WARNING, logger="ihn_cli"):
        precision, graph = choose_graph("tiny-1s", "int8", engine="auto", device="auto", host=AVX2)
    assert precision == "int8" and graph[0] == int8_registry / "m-int8.onnx" and not caplog.records


@pytest.mark.parametrize("host, engine, device, why", [
    (OLD, "auto", "auto", "no int8 dot products"),
    (AVX2, "torch", "auto", "onnx engine"),
    (AVX2, "onnx", "cuda", "on the CPU"),
])
def test_int8_where_it_is_not_faster_or_cannot_run_is_fp32_with_one_warning(int8_registry, caplog, host, engine,
                                                                             device, why):
    with caplog.at_level(logging.WARNING, logger="ihn_cli"):
        precision, graph = choose_graph("tiny-1s", "int8", engine=engine, device=device, host=host)
    assert (precision, graph) == ("fp32", None)
    assert len(caplog.records) == 1
    line = caplog.records[0].getMessage()
    assert "\n" not in line and why in line and line.endswith("using fp32")


def test_auto_takes_int8_only_where_faster_marked_and_without_native_bf16(int8_registry, caplog):
    with caplog.at_level(logging.WARNING, logger="ihn_cli"):
        assert choose_graph("tiny-1s", "auto", engine="auto", device="auto", host=AVX2)[0] == "int8"
        assert choose_graph("tiny-1s", "auto", engine="auto", device="auto", host=OLD) == ("auto", None)
        assert choose_graph("tiny-1s", "auto", engine="auto", device="auto", host=BF16) == ("auto", None)
        assert choose_graph("tiny-1s", "auto", engine="torch", device="auto", host=AVX2) == ("auto", None)
        assert choose_graph("tiny-1s", "fp32", engine="auto", device="auto", host=AVX2) == ("fp32", None)
    assert not caplog.records  # auto and fp32 never warn
    reg = json.loads((int8_registry / "registry.json").read_text())
    reg["models"]["tiny-1s"]["onnx_int8"]["auto"] = False  # accuracy not shown to hold: auto stays fp32
    (int8_registry / "registry.json").write_text(json.dumps(reg))
    assert choose_graph("tiny-1s", "auto", engine="auto", device="auto", host=AVX2) == ("auto", None)


def test_a_stale_int8_graph_is_not_used(int8_registry):
    reg = json.loads((int8_registry / "registry.json").read_text())
    reg["models"]["tiny-1s"]["onnx_int8"]["source_sha256"] = "d" * 64  # made from other weights
    (int8_registry / "registry.json").write_text(json.dumps(reg))
    assert choose_graph("tiny-1s", "int8", engine="auto", device="auto", host=AVX2) == ("fp32", None)


def test_ihn_export_int8_usage_errors(tmp_path):
    weights = tmp_path / "w.pt"
    make_weights(weights)
    r = ihn(["export", "--weights", str(weights), "--precision", "int8", "-o", str(tmp_path / "m.onnx")])
    assert r.exit_code == 2 and "--calibration" in r.stderr
    r = ihn(["export", "--weights", str(weights), "--calibration", str(tmp_path), "-o", str(tmp_path / "m.onnx")])
    assert r.exit_code == 2 and "--precision int8" in r.stderr
    r = ihn(["export", "--weights", str(weights), "--precision", "bf16", "-o", str(tmp_path / "m.onnx")])
    assert r.exit_code == 2 and "fp32 or int8" in r.stderr
    r = ihn(["train", str(tmp_path), "--precision", "int8"])
    assert r.exit_code == 2 and "training runs in fp32 or bf16" in r.stderr
    assert not (tmp_path / "m.onnx").exists()


def test_the_shipped_int8_graph_opens_as_int8_and_auto_takes_it_on_an_avx2_cpu():
    from ihn_cli import engine as eng
    from ihn_cli.quantize import resolve_int8

    graph = resolve_int8("ihn-1s")
    if graph is None:
        pytest.skip("no shipped int8 graph for ihn-1s")
    avx2 = AVX2.with_(runtimes=frozenset({"onnxruntime", "torch"}))
    for precision in ("auto", "int8"):
        opened = eng.open_engine("auto", name="ihn-1s", precision=precision, host=avx2, threads=1)
        assert (opened.engine.name, opened.engine.precision, opened.info["sha256"]) == ("onnx", "int8",
                                                                                      graph[1]["sha256"])
    fp32 = eng.open_engine("auto", name="ihn-1s", precision="fp32", host=avx2, threads=1)
    assert fp32.engine.precision == "fp32"
    assert eng.open_engine("auto", name="ihn-1s", host=OLD.with_(runtimes=avx2.runtimes)).engine.precision == "fp32"
