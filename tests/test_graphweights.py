"""A graph that carries its weights: the torch engine builds the model from the graph's initializers,
exactly (the tensors, their checksum, the answers), and refuses a graph that cannot give them. Weights
stored as float16 read back as the model's weights rounded to float16, and run as the float32 graph."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cli_support import tiny_config
from ihn_cli import weights as W
from ihn_cli.errors import WeightsError
from ihn_cli.export import FORMAT
from ihn_cli.model import build_model

onnx = pytest.importorskip("onnx")
from onnx import helper, numpy_helper  # noqa: E402

from ihn_cli.graphweights import (STATE_KEY, TENSORS_KEY, embed_state, load_float32, read_graph_state,  # noqa: E402
                                  store_float16, strip_debug)


def _model(seed=0):
    torch.manual_seed(seed)
    model = build_model(tiny_config("ihn-1s")).eval()
    for p in model.parameters():  # distinct values everywhere (a fresh GroupNorm is all ones and zeros)
        torch.nn.init.normal_(p, std=0.1)
    return model


def _graph(model, *, precision=None, config=None):
    """A stand-in for an exported graph: the model's tensors as the exporter leaves them (most under
    ``model.KEY``, some renamed, reshaped or transposed), one node, the ``ihn_*`` metadata."""
    config = config or tiny_config("ihn-1s")
    inits = []
    for i, (key, t) in enumerate(model.state_dict().items()):
        a = t.numpy()
        if key.endswith("gma.head.weight"):
            inits.append(numpy_helper.from_array(np.ascontiguousarray(a.reshape(a.shape[0], -1).T), f"val_{i}"))
        elif ".gma." in key and key.endswith(".1.weight"):  # a GroupNorm's scale, as (C, 1, 1)
            inits.append(numpy_helper.from_array(a.reshape(-1, 1, 1), f"val_{i}"))
        else:
            inits.append(numpy_helper.from_array(a, f"model.{key}"))
    node = helper.make_node("Identity", ["src"], ["H"])
    node.metadata_props.add(key="pkg.torch.onnx.stack_trace", value='File "/somewhere/export.py", line 39')
    size = config["image_size"]
    io = [helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, [None, 3, size, size]) for n in ("src", "H")]
    proto = helper.make_model(helper.make_graph([node], "g", io[:1], io[1:], initializer=inits))
    meta = {"ihn_format": FORMAT, "ihn_name": "tiny-1s", "ihn_config": json.dumps(config),
            "ihn_iters": "2", "ihn_scales": "1"}
    if precision:
        meta["ihn_precision"] = precision
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)
    return proto


def _write(proto, path):
    path.write_bytes(proto.SerializeToString())
    return path


def test_the_model_from_a_graph_has_the_exact_tensors_and_answers(tmp_path):
    model = _model()
    proto = _graph(model)
    meta = embed_state(proto, model.state_dict())
    rows = json.loads(meta[STATE_KEY])
    assert {k for k, _, _ in rows} == set(model.state_dict())
    assert [n for k, n, t in rows if t] == [n for k, n, _ in rows if k.endswith("gma.head.weight")]  # transposed
    assert meta[TENSORS_KEY] == W.tensors_sha256(model.state_dict())
    path = _write(proto, tmp_path / "m.onnx")
    sha = W.sha256_file(path)
    loaded, info = W.load_weights(path, expected_sha256=sha)
    assert info["sha256"] == sha and info["name"] == "tiny-1s" and info["config"]["dim"] == 32
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    src, tgt = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    with torch.inference_mode():
        assert torch.equal(model(src, tgt)["H"], loaded(src, tgt)["H"])


def test_strip_debug_drops_the_exporters_records_only():
    proto = _graph(_model())
    before = proto.graph.node[0].SerializeToString()
    strip_debug(proto)
    assert len(proto.graph.node[0].metadata_props) == 0 and proto.graph.node[0].SerializeToString() != before
    assert [p.key for p in proto.metadata_props][:2] == ["ihn_format", "ihn_name"]


def test_a_graph_that_does_not_hold_a_tensor_is_not_given_weights():
    from ihn_cli.errors import ModelError

    model = _model()
    proto = _graph(model)
    del proto.graph.initializer[3]
    with pytest.raises(ModelError, match="does not hold the tensor"):
        embed_state(proto, model.state_dict())


def test_graphs_that_cannot_give_their_weights_are_refused(tmp_path):
    model = _model()
    plain = _write(_graph(model), tmp_path / "plain.onnx")
    with pytest.raises(WeightsError, match=f"does not carry its weights \\(no {STATE_KEY} metadata\\)"):
        W.load_weights(plain)
    int8 = _graph(model, precision="int8")
    embed_state(int8, model.state_dict())
    with pytest.raises(WeightsError, match="is a int8 graph: its weights are not the model's"):
        W.load_weights(_write(int8, tmp_path / "int8.onnx"))
    with pytest.raises(WeightsError, match="checksum mismatch for ONNX graph"):
        W.load_weights(plain, expected_sha256="0" * 64)
    (tmp_path / "junk.onnx").write_bytes(b"\x08\x07junk" * 10)
    with pytest.raises(WeightsError, match="is corrupt or not an ONNX graph|is not an ihn-cli ONNX export"):
        W.load_weights(tmp_path / "junk.onnx")


def test_a_changed_tensor_fails_the_graphs_checksum(tmp_path):
    model = _model()
    proto = _graph(model)
    embed_state(proto, model.state_dict())
    t = proto.graph.initializer[0]
    a = numpy_helper.to_array(t).copy()
    a.reshape(-1)[0] += 1e-3
    t.CopyFrom(numpy_helper.from_array(a, t.name))
    with pytest.raises(WeightsError, match="its tensors do not match their recorded checksum"):
        W.load_weights(_write(proto, tmp_path / "m.onnx"))


def test_tensors_in_other_files_are_refused(tmp_path):
    model = _model()
    proto = _graph(model)
    embed_state(proto, model.state_dict())
    t = proto.graph.initializer[0]
    t.ClearField("raw_data")
    t.data_location = onnx.TensorProto.EXTERNAL
    t.external_data.add(key="location", value="/etc/passwd")
    with pytest.raises(WeightsError, match="keeps tensors in other files"):
        read_graph_state(proto.SerializeToString(), tmp_path / "m.onnx")


def test_the_torch_engine_runs_a_graph_file(tmp_path):
    from ihn_cli.engine import open_engine

    model = _model()
    proto = _graph(model)
    embed_state(proto, model.state_dict())
    path = _write(proto, tmp_path / "m.onnx")
    opened = open_engine("torch", path=path, device="cpu")
    assert opened.engine.name == "torch" and opened.info["sha256"] == W.sha256_file(path)


def _read_by(proto, op="Add"):
    """``proto`` with every initializer read by an ``op`` node (the stand-in graph computes nothing)."""
    for i, t in enumerate(list(proto.graph.initializer)):
        proto.graph.node.append(helper.make_node(op, [t.name, t.name], [f"r{i}"]))
    return proto


def _rounded(state, big):
    """The state dict as a float16-stored graph gives it: the tensors of ``big`` keys rounded to float16."""
    return {k: v.half().float() if k in big else v for k, v in state.items()}


def test_weights_stored_as_float16_read_back_rounded_and_checked(tmp_path):
    model = _model()
    state = model.state_dict()
    proto = _read_by(_graph(model))
    embed_state(proto, state)
    big = {k for k, v in state.items() if v.numel() >= 64}
    assert big and big != set(state)  # some stay float32: too small to be worth it
    fp32_bytes = len(proto.SerializeToString())
    meta = store_float16(proto, state)
    assert len(proto.SerializeToString()) < 0.6 * fp32_bytes
    assert meta[TENSORS_KEY] == W.tensors_sha256(_rounded(state, big))
    casts = [n for n in proto.graph.node if n.op_type == "Cast"]
    assert len(casts) == len(big) and proto.graph.node[: len(casts)] == casts  # before every reader
    path = _write(proto, tmp_path / "m.onnx")
    loaded, info = W.load_weights(path, expected_sha256=W.sha256_file(path))
    assert info["tensors_sha256"] == meta[TENSORS_KEY]
    a, b = _rounded(state, big), loaded.state_dict()
    assert all(b[k].dtype == torch.float32 and torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(state[k], b[k]) for k in big)  # rounded, not the float32 values
    before = proto.SerializeToString()
    store_float16(proto, _rounded(state, big))  # a graph stored so is left as it is
    assert proto.SerializeToString() == before

    t = next(t for t in proto.graph.initializer if t.data_type == onnx.TensorProto.FLOAT16)
    a16 = numpy_helper.to_array(t).copy()
    a16.reshape(-1)[0] += np.float16(0.01)
    t.CopyFrom(numpy_helper.from_array(a16, t.name))
    with pytest.raises(WeightsError, match="its tensors do not match their recorded checksum"):
        W.load_weights(_write(proto, tmp_path / "changed.onnx"))


def test_float16_storage_keeps_float32_what_it_would_clip_or_what_is_not_data():
    model = _model()
    state = model.state_dict()
    with torch.no_grad():
        state["encoder.stem.0.weight"][0, 0, 0, 0] = 7e4  # beyond float16's 65504
    proto = _graph(model)
    for i, t in enumerate(list(proto.graph.initializer)):  # one weight read by an op other than compute
        op = "Expand" if t.name == "model.encoder.unit1.1.conv1.weight" else "Add"
        proto.graph.node.append(helper.make_node(op, [t.name, t.name], [f"r{i}"]))
    embed_state(proto, state)
    store_float16(proto, state)
    kinds = {t.name: t.data_type for t in proto.graph.initializer}
    assert kinds["model.encoder.stem.0.weight"] == kinds["model.encoder.unit1.1.conv1.weight"] == onnx.TensorProto.FLOAT
    assert kinds["model.encoder.unit1.1.conv2.weight.float16"] == onnx.TensorProto.FLOAT16
    back = read_graph_state(proto.SerializeToString(), "m.onnx")[1]
    assert back["encoder.stem.0.weight"][0] == 7e4


def test_load_float32_gives_plain_float32_initializers_of_the_stored_values():
    model = _model()
    state = model.state_dict()
    proto = _read_by(_graph(model))
    embed_state(proto, state)
    store_float16(proto, state)
    stored = read_graph_state(proto.SerializeToString(), "m.onnx")[1]
    assert load_float32(proto) and not load_float32(proto)
    assert all(t.data_type == onnx.TensorProto.FLOAT for t in proto.graph.initializer)
    assert not [n for n in proto.graph.node if n.op_type == "Cast"]
    back = read_graph_state(proto.SerializeToString(), "m.onnx")[1]
    assert all(torch.equal(stored[k], back[k]) for k in stored)
