"""The openvino engine: when ``--engine auto`` takes it, its bf16 graph (heavy ops bf16, the rest
fp32), the path without torch, the shipped graphs on it equal to their weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from cli_support import ihn, make_pair, make_weights
from ihn_cli import engine as eng
from ihn_cli.errors import ModelError
from ihn_cli.host import Host

# The real CPU (the session fixture in conftest.py makes the library see one without native bf16).
NATIVE_BF16 = Host.probe().native_bf16


def host(*flags, runtimes=("onnxruntime", "openvino", "torch"), gpu=False):
    """A machine whose CPU has ``flags``, with those runtimes and (or not) a GPU."""
    return Host(cpu_flags=frozenset(flags), runtimes=frozenset(runtimes), gpu=gpu)


def test_auto_takes_openvino_for_many_pairs_on_a_cpu_with_native_bf16(tmp_path):
    ok = dict(device="auto", precision="auto", onnx_file=tmp_path / "m.onnx", host=host("amx_bf16"))
    assert eng.choose("auto", **ok, many=True)[0] == "openvino"
    assert eng.choose("auto", **ok)[0] == "onnx"  # a single pair starts faster on onnxruntime
    assert eng.choose("auto", **{**ok, "precision": "bf16"})[0] == "openvino"  # bf16 asked for: a bf16 engine
    assert eng.choose("auto", **{**ok, "precision": "fp32"}, many=True)[0] == "onnx"
    assert eng.choose("auto", **ok, many=True, iters_ok=False)[0] == "torch"
    assert eng.choose("auto", **{**ok, "onnx_file": None}, many=True)[0] == "torch"
    no_ort = host("amx_bf16", runtimes=("openvino", "torch"))  # openvino does not need onnxruntime
    assert eng.choose("auto", **{**ok, "host": no_ort}, many=True)[0] == "openvino"
    assert eng.choose("auto", **{**ok, "host": host("amx_bf16", runtimes=("torch",))}, many=True)[0] == "torch"
    no_bf16 = host("avx2", runtimes=("openvino", "torch"))
    assert eng.choose("auto", **{**ok, "host": no_bf16}, many=True)[0] == "torch"  # no onnxruntime, no native bf16
    gpu = host("amx_bf16", gpu=True)
    assert eng.choose("auto", **{**ok, "host": gpu}, many=True)[0] == "torch"  # the GPU


def test_openvino_asked_for_runs_or_says_why(tmp_path):
    ok = dict(device="auto", precision="bf16", onnx_file=tmp_path / "m.onnx", host=host("avx2"))
    assert eng.choose("openvino", **ok) == ("openvino", "asked for")
    with pytest.raises(ModelError, match="--engine openvino: the model has no exported ONNX graph"):
        eng.choose("openvino", **{**ok, "onnx_file": None})
    with pytest.raises(ModelError, match="--engine openvino: the openvino engine runs on the CPU"):
        eng.choose("openvino", **{**ok, "device": "cuda"})
    with pytest.raises(ModelError, match="iterations it was exported with"):
        eng.choose("openvino", **ok, iters_ok=False)
    with pytest.raises(ModelError, match="--engine openvino: OpenVINO is not installed") as e:
        eng.choose("openvino", **{**ok, "host": host("avx2", runtimes=("onnxruntime",))})
    assert e.value.hint == "pip install 'ihn-cli[openvino]'"


def _tiny_graph():
    """An OpenVINO model of two inputs: a 3x3 convolution, a bias, a ReLU, a matrix product over 32
    terms to 16 columns, a Floor; a matrix product over 3 terms of the second input (as a
    projection); and, a second output, one over 32 terms to 2 columns (as the GMA's head)."""
    ov = pytest.importorskip("openvino")
    import openvino.opset13 as ops

    rng = np.random.default_rng(0)
    const = lambda *shape: ops.constant(rng.standard_normal(shape).astype(np.float32))  # noqa: E731
    x = ops.parameter([1, 4, 8, 8], np.float32, name="x")
    pts = ops.parameter([1, 16, 3], np.float32, name="pts")
    conv = ops.relu(ops.add(ops.convolution(x, const(8, 4, 3, 3), [1, 1], [1, 1], [1, 1], [1, 1]), const(1, 8, 1, 1)))
    flat = ops.reshape(conv, ops.constant(np.array([1, 16, 32], np.int64)), False)
    wide = ops.matmul(flat, const(32, 16), False, False)
    floor = ops.floor(wide)
    narrow = ops.matmul(pts, const(3, 16), False, False)
    head = ops.matmul(flat, const(32, 2), False, False)
    return ov, ov.Model([ops.add(floor, narrow), head], [x, pts], "tiny")


def _types(model, kind):
    return [op.get_output_element_type(0) for op in model.get_ordered_ops() if op.get_type_name() == kind]


def test_bf16_regions_put_the_network_in_bf16_and_the_rest_in_fp32():
    from ihn_cli.openvino_engine import bf16_regions

    ov, model = _tiny_graph()
    assert bf16_regions(model) == 5  # convolution, bias, ReLU, reshape, the 32-term product
    bf16, f32 = ov.Type.bf16, ov.Type.f32
    assert (_types(model, "Convolution"), _types(model, "Relu"), _types(model, "Reshape")) == ([bf16],) * 3
    # The 3-term product of fp32 points and the 2-column product of bf16 values stay fp32.
    products = {(op.input(0).get_shape()[-1], op.get_output_shape(0)[-1]): op.get_output_element_type(0)
                for op in model.get_ordered_ops() if op.get_type_name() == "MatMul"}  # (terms, columns): type
    assert products == {(32, 16): bf16, (3, 16): f32, (32, 2): f32}
    assert _types(model, "Floor") == [f32] and model.output(0).get_element_type() == f32


def test_bf16_convolutions_get_their_input_channels_padded_to_a_block_with_the_same_values():
    from ihn_cli.openvino_engine import CHANNEL_BLOCK, padded_channels

    ov = pytest.importorskip("openvino")
    import openvino.opset13 as ops

    rng = np.random.default_rng(2)

    def model(channels):  # an fp32 input, converted to bf16 for one 3x3 convolution per channel count
        x = ops.parameter([2, channels, 6, 6], ov.Type.f32, name="x")
        w = rng.standard_normal((8, channels, 3, 3)).astype(np.float32)
        y = ops.convolution(ops.convert(x, ov.Type.bf16), ops.convert(ops.constant(w), ov.Type.bf16),
                            [1, 1], [1, 1], [1, 1], [1, 1])
        return ov.Model([ops.convert(y, ov.Type.f32)], [x])

    core = ov.Core()
    for channels, padded in ((164, 176), (20, 32), (162, None), (160, None), (3, None)):
        m = model(channels)
        feed = {"x": rng.standard_normal((2, channels, 6, 6)).astype(np.float32)}
        ref = core.compile_model(m.clone(), "CPU", {"INFERENCE_PRECISION_HINT": ov.Type.f32})(feed)[0]
        assert padded_channels(m) == (padded is not None)
        conv = next(op for op in m.get_ordered_ops() if op.get_type_name() == "Convolution")
        assert [conv.input(i).get_shape()[1] for i in (0, 1)] == [padded or channels] * 2  # data, weights
        got = core.compile_model(m, "CPU", {"INFERENCE_PRECISION_HINT": ov.Type.f32})(feed)[0]
        # Each added term is an exact zero; a kernel may add the rest in another order, and the
        # bf16 output rounds, so one bf16 step at most.
        assert np.abs(got - ref).max() <= 2**-7 * np.abs(ref).max()
    assert CHANNEL_BLOCK == 16
    x = ops.parameter([1, 164, 6, 6], ov.Type.f32)
    fp32 = ops.convolution(x, ops.constant(np.ones((8, 164, 3, 3), np.float32)), [1, 1], [1, 1], [1, 1], [1, 1])
    assert padded_channels(ov.Model([fp32], [x])) == 0  # fp32: left as it is


@pytest.mark.slow
def test_the_shipped_graph_in_bf16_gives_the_same_answer_with_its_convolutions_padded():
    from ihn_cli.openvino_engine import bf16_regions, faster_lookup, padded_channels

    path, _ = _openvino_graph()
    import openvino as ov

    core = ov.Core()
    x = np.random.default_rng(3).random((1, 3, 128, 128), np.float32)
    outs = []
    for pad in (False, True):
        m = core.read_model(str(path))
        m.reshape({"src": [1, 3, 128, 128], "tgt": [1, 3, 128, 128]})
        faster_lookup(m)
        bf16_regions(m)
        if pad:
            assert padded_channels(m) == 6  # the motion encoder's first convolution, 164 channels, per iteration
        compiled = core.compile_model(m, "CPU", {"INFERENCE_PRECISION_HINT": ov.Type.f32})
        outs.append(compiled({"src": x, "tgt": x[:, ::-1].copy()})[compiled.output("H")])
    assert np.abs(outs[0] - outs[1]).max() <= 1e-3 * np.abs(outs[0]).max()  # equal here; see above


@pytest.mark.skipif(not NATIVE_BF16, reason="the CPU has no native bf16")
def test_the_bf16_graph_stays_close_to_fp32():
    from ihn_cli.openvino_engine import bf16_regions

    ov, model = _tiny_graph()
    rng = np.random.default_rng(1)
    feed = {"x": rng.standard_normal((1, 4, 8, 8)).astype(np.float32),
            "pts": rng.standard_normal((1, 16, 3)).astype(np.float32)}
    core = ov.Core()
    run = lambda m: core.compile_model(m, "CPU", {"INFERENCE_PRECISION_HINT": ov.Type.f32})(feed)[0]  # noqa: E731
    ref = run(model.clone())
    bf16_regions(model)
    got = run(model)
    assert not np.array_equal(got, ref)  # it did run in bf16
    assert np.abs(got - ref).max() <= 0.02 * np.abs(ref).max() + 1.0  # + 1: a Floor may step


def _openvino_graph(name="ihn-1s"):
    pytest.importorskip("openvino")
    from ihn_cli.weights import resolve_onnx

    graph = resolve_onnx(name)
    if graph is None:
        pytest.skip(f"no shipped ONNX graph for {name}")
    return graph


def test_precision_follows_the_cpu():
    from ihn_cli.openvino_engine import OpenVinoEngine

    path, _ = _openvino_graph()
    engine = OpenVinoEngine(path, precision="bf16")  # the session fixture: no native bf16
    assert (engine.precision, engine.precision_reason) == ("fp32", "bf16 asked for, but the CPU has no native "
                                                           "bf16 (no amx_bf16 or avx512_bf16 flag)")
    assert OpenVinoEngine(path).precision == "fp32"
    engine = OpenVinoEngine(path, host=host("avx512_bf16"))
    assert (engine.precision, engine.precision_reason) == ("bf16", "the CPU has native bf16 (avx512_bf16)")
    assert OpenVinoEngine(path, precision="fp32").precision == "fp32"
    assert (engine.iters, engine.scales, engine.meta["ihn_name"]) == (6, 1, "ihn-1s")


def test_chunks_of_one_pair_for_a_two_scale_model_on_one_thread(monkeypatch):
    from ihn_cli import openvino_engine as ove

    assert [ove.chunk_size(2, t) for t in (1, 2)] == [1, eng.CPU_CHUNK]
    assert [ove.chunk_size(1, t) for t in (1, 2)] == [eng.CPU_CHUNK] * 2
    monkeypatch.setattr(ove, "_cores", lambda: 1)  # no thread count given: one per core
    assert (ove.chunk_size(2, None), ove.chunk_size(2, 2)) == (1, eng.CPU_CHUNK)
    monkeypatch.setattr(ove, "_cores", lambda: 8)
    assert ove.chunk_size(2, None) == eng.CPU_CHUNK


@pytest.mark.slow
@pytest.mark.parametrize("name, threads, chunks", [("ihn-1s", 1, [eng.CPU_CHUNK, 1]), ("ihn-2s", 1, [1] * 5),
                                                   ("ihn-2s", 2, [eng.CPU_CHUNK, 1])])
def test_run_feeds_the_network_in_those_chunks(name, threads, chunks, monkeypatch):
    from ihn_cli.openvino_engine import OpenVinoEngine

    path, _ = _openvino_graph(name)
    engine = OpenVinoEngine(path, threads=threads)
    seen, real = [], engine._request
    monkeypatch.setattr(engine, "_request", lambda n: seen.append(n) or real(n))
    x = np.random.default_rng(0).random((5, 3, 128, 128), np.float32)
    H, _ = engine.run(x, x[::-1].copy(), engine.iters, engine.scales)
    assert seen == chunks and H.shape == (5, 3, 3)


@pytest.mark.slow
def test_the_records_say_openvino(tmp_path):
    _openvino_graph()
    a, b = make_pair(tmp_path)
    rec = json.loads(ihn(["align", a, b, "--engine", "openvino", "--format", "json"]).stdout)
    assert (rec["engine"], rec["precision"]) == ("openvino", "fp32")  # the session fixture: no native bf16
    r = ihn(["align", a, b, "--engine", "openvino", "--iters", "3"])
    assert (r.exit_code, r.stdout) == (6, "") and "iterations" in r.stderr
    make_weights(tmp_path / "w.pt")
    r = ihn(["align", a, b, "--weights", str(tmp_path / "w.pt"), "--engine", "openvino"])
    assert (r.exit_code, r.stdout) == (6, "") and "--engine openvino needs an ONNX graph" in r.stderr


@pytest.mark.slow
def test_align_on_the_openvino_engine_never_imports_torch(tmp_path):
    _openvino_graph()
    a, b = make_pair(tmp_path)
    code = ("import sys; from ihn_cli.cli import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n    code = e.code\n"
            "sys.stderr.write('TORCH=%s EXIT=%s' % ('torch' in sys.modules, code))")
    for args in (["--engine", "openvino", "-o", "w.png", "--overlay", "o.png"],
                 ["--engine", "openvino", "--init", "auto", "--confidence", "full", "--refine", "ecc"]):
        r = subprocess.run([sys.executable, "-c", code, "align", a, b, *args], capture_output=True, text=True,
                           timeout=300, cwd=tmp_path, env=dict(os.environ, CUDA_VISIBLE_DEVICES=""))
        assert r.stderr.endswith("TORCH=False EXIT=0"), r.stderr
        rec = json.loads(r.stdout)
        assert rec["engine"] == "openvino" and rec["precision"] == ("bf16" if NATIVE_BF16 else "fp32")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ihn-1s", "ihn-mov-1s"])
def test_each_shipped_graph_on_openvino_equals_its_weights(name):
    """fp32: the torch model's corners within 0.01 px; bf16 (where native): within 0.1 px (the torch
    engine's own bf16 path moves them by ~0.03 px on these pairs)."""
    from test_engine import _val_pairs

    from ihn_cli.api import Aligner
    from ihn_cli.openvino_engine import OpenVinoEngine
    from ihn_cli.pipeline import NETWORK

    path, onnx_entry = _openvino_graph(name)
    ref = Aligner.from_pretrained(name, engine="torch", device="cpu", precision="fp32", pipeline=NETWORK)
    pairs = _val_pairs(4)
    expected = ref.align_batch(pairs)
    tolerances = {"fp32": (0.01, 0.01)}  # corners px, mask
    if NATIVE_BF16:
        tolerances["bf16"] = (0.1, 0.02)
    for prec, (tol, mask_tol) in tolerances.items():
        engine = OpenVinoEngine(path, expected_sha256=onnx_entry["sha256"], precision=prec, host=Host.probe())
        assert engine.precision == prec
        got = Aligner(engine, engine.config, name=name, pipeline=NETWORK).align_batch(pairs)
        for a, b in zip(got, expected):
            assert np.abs(a.corners - b.corners).max() < tol, prec  # px, in the 128 x 128 pairs
            if b.mask is not None:
                assert np.abs(a.mask - b.mask).max() < mask_tol, prec


@pytest.mark.slow
def test_compiled_graphs_are_cached_and_an_unwritable_cache_costs_only_the_compilation(tmp_path, monkeypatch):
    from ihn_cli.openvino_engine import OpenVinoEngine

    path, _ = _openvino_graph()
    x = np.random.default_rng(0).random((1, 3, 128, 128), dtype=np.float32)
    y = x[:, :, ::-1].copy()
    monkeypatch.setenv("IHN_CACHE_DIR", str(tmp_path / "cache"))
    first, _ = OpenVinoEngine(path).run(x, y, 6, 1)
    blobs = list((tmp_path / "cache" / "openvino").glob("*.blob"))
    assert len(blobs) == 1
    again, _ = OpenVinoEngine(path).run(x, y, 6, 1)  # loaded from the cache
    np.testing.assert_array_equal(again, first)
    assert list((tmp_path / "cache" / "openvino").glob("*.blob")) == blobs
    blobs[0].chmod(0o600)
    blobs[0].write_bytes(blobs[0].read_bytes()[:1000])  # damaged: compiled again
    np.testing.assert_array_equal(OpenVinoEngine(path).run(x, y, 6, 1)[0], first)
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("IHN_CACHE_DIR", str(blocker / "cache"))  # under a file: cannot be made
    np.testing.assert_array_equal(OpenVinoEngine(path).run(x, y, 6, 1)[0], first)
    monkeypatch.setenv("IHN_CACHE_DIR", "")  # the cache off
    monkeypatch.chdir(tmp_path)
    np.testing.assert_array_equal(OpenVinoEngine(path).run(x, y, 6, 1)[0], first)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "file"]
