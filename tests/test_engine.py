"""Engines: the choice of ``--engine auto|onnx|torch``, the onnx path without torch, the shipped
graphs equal to their weights, the JSON records saying which engine ran."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cli_support import VAL, ihn, make_pair, make_weights
from ihn_cli import engine as eng
from ihn_cli.errors import InputError, ModelError
from ihn_cli.host import Host

ROOT = Path(__file__).resolve().parent.parent


def host(*flags, runtimes=("onnxruntime", "torch"), gpu=False):
    """A machine whose CPU has ``flags``, with those runtimes and (or not) a GPU."""
    return Host(cpu_flags=frozenset(flags), runtimes=frozenset(runtimes), gpu=gpu)


def test_auto_takes_onnx_only_where_it_can_do_what_is_asked(tmp_path):
    graph = tmp_path / "m.onnx"
    plain = host("avx2")  # no OpenVINO: its choice is in test_openvino_engine.py
    ok = dict(device="auto", precision="auto", onnx_file=graph, host=plain)
    assert eng.choose("auto", **ok)[0] == "onnx"
    assert eng.choose("torch", **ok) == ("torch", "asked for")
    assert eng.choose("auto", **{**ok, "onnx_file": None}) == ("torch", "the model has no exported ONNX graph")
    # bf16 asked for where the CPU has no native bf16 is fp32, on the fastest fp32 engine.
    assert eng.choose("auto", **{**ok, "precision": "bf16"})[0] == "onnx"
    assert eng.choose("onnx", **{**ok, "precision": "bf16"}) == ("onnx", "asked for")
    assert eng.choose("auto", **{**ok, "device": "cuda"})[0] == "torch"
    assert eng.choose("auto", **ok, iters_ok=False)[0] == "torch"
    # Many pairs on a CPU with native bf16: torch bf16 (faster per pair once loaded); a single pair: onnx.
    amx = {**ok, "host": host("amx_bf16")}
    assert eng.choose("auto", **amx, many=True)[0] == "torch"
    assert eng.choose("auto", **amx)[0] == "onnx"
    assert eng.choose("auto", **{**amx, "precision": "fp32"}, many=True)[0] == "onnx"
    # bf16 asked for on a CPU with native bf16: a bf16 engine; onnx cannot.
    assert eng.choose("auto", **{**amx, "precision": "bf16"}) == (
        "torch", "bf16 asked for on a CPU with native bf16: torch in bf16 is faster per pair")
    with pytest.raises(ModelError, match="--engine onnx: the onnx engine computes in fp32"):
        eng.choose("onnx", **{**amx, "precision": "bf16"})
    assert eng.choose("auto", **ok, many=True)[0] == "onnx"
    gpu = {**ok, "host": host("avx2", gpu=True)}
    assert eng.choose("auto", **gpu) == ("torch", "the onnx engine runs on the CPU")
    assert eng.choose("auto", **{**gpu, "device": "cpu"})[0] == "onnx"
    bare = {**ok, "device": "cpu", "host": host("avx2", runtimes=("torch",))}
    assert eng.choose("auto", **bare) == ("torch", "onnxruntime is not installed")
    with pytest.raises(ModelError, match="--engine onnx: onnxruntime is not installed"):
        eng.choose("onnx", **bare)
    with pytest.raises(InputError, match="unknown engine"):
        eng.choose("tensorrt", **ok)


def test_without_torch_auto_takes_onnx_and_torch_asked_for_names_the_extra(tmp_path):
    light = host("avx2", runtimes=("onnxruntime",))
    ok = dict(device="auto", precision="auto", onnx_file=tmp_path / "m.onnx", host=light)
    assert eng.choose("auto", **ok)[0] == "onnx"
    assert eng.choose("auto", **{**ok, "host": light.with_(gpu=True)})[0] == "onnx"  # no torch: no CUDA either
    with pytest.raises(ModelError, match="--engine torch needs torch") as e:
        eng.choose("torch", **ok)
    assert e.value.hint == "pip install 'ihn-cli[torch]'"
    with pytest.raises(ModelError, match="needs torch") as e:
        eng.choose("auto", **ok, iters_ok=False)
    assert "iterations" in e.value.message and e.value.hint == "pip install 'ihn-cli[torch]'"
    with pytest.raises(ModelError, match="needs torch"):
        eng.open_engine(path=tmp_path / "w.pt", host=light)


def test_every_engine_is_an_Engine_and_open_engine_makes_each(tmp_path):
    from ihn_cli.model import PRESETS, build_model

    path, entry = _shipped("ihn-1s")
    plain = host("avx2", runtimes=("onnxruntime", "openvino", "torch"))
    config = {**PRESETS["ihn-1s"], "dim": 16, "n1": 16}
    made = eng.open_engine(model=build_model(config), config=config, device="cpu", host=plain, threads=1)
    assert isinstance(made.engine, eng.Engine) and made.engine.name == "torch" and not made.engine.fixed
    assert made.engine.threads == 1
    onnx = eng.open_engine("auto", name="ihn-1s", precision="fp32", host=plain, threads=1)  # auto: int8 here
    assert isinstance(onnx.engine, eng.Engine) and onnx.engine.fixed and onnx.engine.threads == 1
    assert (onnx.engine.name, onnx.reason, onnx.info["sha256"]) == ("onnx", "onnxruntime and the model's ONNX graph "
                                                                     "are here", entry["sha256"])
    assert eng.open_engine(model=onnx.engine, host=plain).engine is onnx.engine  # an engine: as it is
    with pytest.raises(ModelError, match="unknown precision"):
        eng.open_engine(name="ihn-1s", precision="fp16", host=plain)
    # The one check of a graph's settings, wherever it runs.
    with pytest.raises(InputError, match="runs 6 iterations and 1 scale"):
        eng.check_settings(onnx.engine, 3, 1)
    eng.check_settings(made.engine, 3, 1)  # torch runs any


def test_bf16_without_native_bf16_is_fp32_with_one_warning_on_every_engine(caplog):
    _shipped("ihn-1s")
    plain = host("avx2", runtimes=("onnxruntime", "openvino", "torch"))
    kinds = ["auto", "onnx", "torch"] + (["openvino"] if Host.probe().has("openvino") else [])
    for kind in kinds:
        caplog.clear()
        opened = eng.open_engine(kind, name="ihn-1s", precision="bf16", device="cpu", host=plain)
        assert opened.engine.name == ("onnx" if kind == "auto" else kind)
        assert opened.engine.precision == "fp32"
        assert opened.engine.precision_reason == ("bf16 asked for, but the CPU has no native bf16 "
                                                  "(no amx_bf16 or avx512_bf16 flag)")
        [warning] = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
        assert warning == opened.engine.precision_reason + f"; using fp32 on the {opened.engine.name} engine"


def _shipped(name):
    from ihn_cli.weights import resolve_onnx

    graph = resolve_onnx(name)
    if graph is None:
        pytest.skip(f"no shipped ONNX graph for {name}")
    return graph


@pytest.mark.slow
def test_align_on_the_onnx_engine_never_imports_torch(tmp_path):
    _shipped("ihn-1s")
    a, b = make_pair(tmp_path)
    code = ("import sys; from ihn_cli.cli import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n    code = e.code\n"
            "sys.stderr.write('TORCH=%s EXIT=%s' % ('torch' in sys.modules, code))")
    for args in (["--engine", "onnx", "-o", "w.png", "--overlay", "o.png"],
                 ["--init", "auto", "--confidence", "full", "--refine", "ecc"]):  # auto picks onnx here
        r = subprocess.run([sys.executable, "-c", code, "align", a, b, *args], capture_output=True, text=True,
                           timeout=300, cwd=tmp_path, env=dict(os.environ, CUDA_VISIBLE_DEVICES=""))
        assert r.stderr.endswith("TORCH=False EXIT=0"), r.stderr
        assert json.loads(r.stdout)["engine"] == "onnx"


@pytest.mark.slow
def test_the_default_onnx_align_leaves_the_heavy_modules_out_and_numpys_blas_at_one_thread():
    # The example photographs: the default pipeline's usual path (its full-resolution stage
    # sure at once). numpy.ma comes with np.median, np.percentile and np.unique.
    _shipped("ihn-1s")
    ex = Path(__file__).resolve().parent.parent / "examples"
    code = ("import os, sys; from ihn_cli.cli import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n    code = e.code\n"
            "heavy = sorted(m for m in ('torch', 'ihn_cli.model', 'numpy.ma', 'rich') if m in sys.modules)\n"
            "sys.stderr.write('HEAVY=%s BLAS=%s EXIT=%s' % (heavy, os.environ.get('OPENBLAS_NUM_THREADS'), code))")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    r = subprocess.run([sys.executable, "-c", code, "align", str(ex / "coffee_src.jpg"), str(ex / "coffee_tgt.jpg"),
                        "--engine", "onnx"], capture_output=True, text=True, timeout=300,
                       env=dict(env, CUDA_VISIBLE_DEVICES=""))
    assert r.stderr.endswith("HEAVY=[] BLAS=1 EXIT=0"), r.stderr
    assert json.loads(r.stdout)["refine_status"] == "ok"


def test_the_onnx_engine_plans_its_memory_only_for_many_pairs():
    path, entry = _shipped("ihn-1s")
    for many in (False, True):
        engine = eng.OnnxEngine(path, expected_sha256=entry["sha256"], many=many)
        assert engine.ort.get_session_options().enable_mem_pattern is many


def test_the_onnx_engine_checks_its_file_before_opening_it(tmp_path):
    from ihn_cli.errors import WeightsError

    with pytest.raises(WeightsError, match="cannot read ONNX file"):
        eng.OnnxEngine(tmp_path / "missing.onnx")
    (tmp_path / "g.onnx").write_bytes(b"not the registry's graph")
    with pytest.raises(WeightsError, match="checksum mismatch for ONNX graph"):
        eng.OnnxEngine(tmp_path / "g.onnx", expected_sha256="0" * 64)


def test_numpys_blas_is_left_as_set_or_as_loaded(monkeypatch):
    from ihn_cli.runtime import single_threaded_numpy_blas

    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    assert single_threaded_numpy_blas() is False  # numpy is loaded in this process: too late
    assert os.environ["OPENBLAS_NUM_THREADS"] == "2"  # the user's own setting stands


@pytest.mark.slow
def test_the_records_say_the_engine(tmp_path):
    a, b = make_pair(tmp_path)
    make_weights(tmp_path / "w.pt")
    rec = json.loads(ihn(["align", a, b, "--weights", str(tmp_path / "w.pt")]).stdout)
    assert rec["engine"] == "torch"  # a weights file runs on torch
    r = ihn(["align", a, b, "--weights", str(tmp_path / "w.pt"), "--engine", "onnx"])
    assert (r.exit_code, r.stdout) == (6, "") and "--engine onnx needs an ONNX graph" in r.stderr
    _shipped("ihn-1s")
    rec = json.loads(ihn(["align", a, b, "--engine", "onnx", "--precision", "fp32", "--format", "json"]).stdout)
    assert (rec["engine"], rec["precision"]) == ("onnx", "fp32")  # auto may take the int8 graph (test_quantize)
    r = ihn(["align", a, b, "--engine", "onnx", "--precision", "bf16"])  # the tests' CPU: no native bf16
    assert r.exit_code == 0 and json.loads(r.stdout)["precision"] == "fp32"
    r = ihn(["align", a, b, "--engine", "onnx", "--iters", "3"])
    assert r.exit_code == 6 and "iterations" in r.stderr
    rec = json.loads(ihn(["align", a, b, "--iters", "3", "--passes", "1"]).stdout)
    assert (rec["engine"], rec["iters"]) == ("torch", 3)  # auto: the graph runs 6 iterations, torch any


def _val_pairs(n: int):
    """A few 128 x 128 val pairs (the paper's protocol), or synthetic texture pairs without the photos."""
    from ihn_cli.evaluate import synthetic_pairs

    if VAL.is_dir():
        from ihn_cli.data import load_folder

        images, _ = load_folder(str(VAL))
        pairs = synthetic_pairs(images[:n], 1, seed=1234)
    else:
        from cli_support import textured

        pairs = synthetic_pairs([textured(i, 320, 240) for i in range(n)], 1, seed=1234)
    return list(zip(pairs.src, pairs.tgt))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ihn-1s", "ihn-2s", "ihn-mov-1s", "ihn-mov-2s"])
def test_each_shipped_graph_equals_its_weights(name):
    from ihn_cli.api import Aligner
    from ihn_cli.pipeline import NETWORK
    from ihn_cli.weights import resolve

    path, onnx_entry = _shipped(name)
    _, entry = resolve(name)
    assert onnx_entry["source_sha256"] == entry["sha256"]
    onnx = Aligner.from_pretrained(name, engine="onnx", precision="fp32", pipeline=NETWORK)  # auto: maybe int8
    torch_ = Aligner.from_pretrained(name, engine="torch", device="cpu", precision="fp32", pipeline=NETWORK)
    assert torch_.info["sha256"] == onnx_entry["sha256"]  # one file: the graph, and the weights it carries
    pairs = _val_pairs(4)
    for a, b in zip(onnx.align_batch(pairs), torch_.align_batch(pairs)):
        assert np.abs(a.corners - b.corners).max() < 0.01  # px, in the 128 x 128 pairs
        if b.mask is not None:
            assert np.abs(a.mask - b.mask).max() < 0.01


@pytest.mark.slow
def test_the_graph_optimised_for_this_machine_is_kept_and_gives_the_same_answers(tmp_path, monkeypatch):
    path, onnx_entry = _shipped("ihn-1s")
    rng = np.random.default_rng(3)
    src = rng.random((2, 3, 128, 128), dtype=np.float32)
    tgt = np.roll(src, 3, axis=3)
    monkeypatch.setenv("IHN_CACHE_DIR", "")
    plain = eng.OnnxEngine(path, expected_sha256=onnx_entry["sha256"])
    assert plain.graph_from == "optimised"
    H, _ = plain.run(src, tgt, 6, 1)
    cache = tmp_path / "cache"
    monkeypatch.setenv("IHN_CACHE_DIR", str(cache))
    seen = []
    for _ in range(2):
        e = eng.OnnxEngine(path, expected_sha256=onnx_entry["sha256"])
        seen.append(e.graph_from)
        assert np.array_equal(e.run(src, tgt, 6, 1)[0], H)  # the same graph: bit for bit
        assert e.meta["ihn_name"] == "ihn-1s"
    assert seen == ["saved", "cached"]
    kept, record = sorted(cache.iterdir())  # the graph and its record; no temporary file left beside them
    assert kept.name.startswith(onnx_entry["sha256"][:32]) and kept.suffix == ".onnx"
    assert record.name == kept.name + ".sha256"
    kept.write_bytes(b"not a graph")  # a damaged cached file is optimised again and replaced
    e = eng.OnnxEngine(path)
    assert e.graph_from == "saved" and np.array_equal(e.run(src, tgt, 6, 1)[0], H)
    assert sorted(p.name for p in cache.iterdir()) == [kept.name, record.name] and kept.stat().st_size > 1000


def test_an_unwritable_cache_only_costs_the_optimisation(tmp_path, monkeypatch):
    path, _ = _shipped("ihn-1s")
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("IHN_CACHE_DIR", str(blocker / "cache"))  # under a file: cannot be made
    assert eng.OnnxEngine(path).graph_from == "optimised"
    # A folder that takes the file's name but not its bytes (a full disk): onnxruntime's write fails.
    import tempfile

    monkeypatch.setenv("IHN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(tempfile, "mkstemp",
                        lambda **kw: (os.open(os.devnull, os.O_RDONLY), str(tmp_path / "missing" / "x.tmp")))
    assert eng.OnnxEngine(path).graph_from == "optimised"
    assert list((tmp_path / "cache").iterdir()) == []
