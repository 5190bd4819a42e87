"""Weights files and the registry: round trip, tampering, malicious pickles, mismatches, names."""

from __future__ import annotations

import json
import os
import pickle
import zipfile

import pytest
import torch

from ihn_cli import weights as W
from ihn_cli.errors import ModelError, WeightsError
from ihn_cli.model import PRESETS, build_model


@pytest.fixture()
def wdir(tmp_path, monkeypatch):
    """A private weights folder (IHN_WEIGHTS_DIR) with a registry listing all presets, untrained."""
    d = tmp_path / "weights"
    d.mkdir()
    reg = {"models": {n: {"file": None, "sha256": None, "config": c} for n, c in PRESETS.items()}}
    (d / "registry.json").write_text(json.dumps(reg))
    monkeypatch.setenv("IHN_WEIGHTS_DIR", str(d))
    return d


def _model(name="ihn-1s", seed=0):
    torch.manual_seed(seed)
    return build_model(dict(PRESETS[name])).eval()


def _inputs():
    g = torch.Generator().manual_seed(1)
    return torch.rand(1, 3, 128, 128, generator=g), torch.rand(1, 3, 128, 128, generator=g)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """An ihn-1s weights file, its sha256 and the model's output on a fixed input."""
    path = tmp_path_factory.mktemp("w") / "ihn-1s.pt"
    model = _model()
    meta = {"steps": 10, "pairs_seen": 20, "batch": 2, "hardware": "cpu", "val_mace": 12.5}
    sha = W.save_weights(path, model, PRESETS["ihn-1s"], "ihn-1s", meta)
    with torch.inference_mode():
        H = model(*_inputs(), iters=3)["H"]
    return path, sha, H


def test_round_trip_gives_identical_outputs(saved):
    path, sha, H_ref = saved
    assert sha == W.sha256_file(path)
    model, info = W.load_weights(path, expected_sha256=sha)
    assert not model.training
    with torch.inference_mode():
        H = model(*_inputs(), iters=3)["H"]
    assert torch.equal(H, H_ref)
    assert info["format"] == "ihn-cli-weights" and info["version"] == 1 and info["name"] == "ihn-1s"
    assert info["config"] == PRESETS["ihn-1s"]
    assert info["meta"] == {"steps": 10, "pairs_seen": 20, "batch": 2, "hardware": "cpu", "val_mace": 12.5}
    assert info["sha256"] == sha and "state_dict" not in info
    # The file is a plain dict with float32, contiguous tensors, and no temp file was left behind.
    blob = torch.load(path, map_location="cpu", weights_only=True)
    assert set(blob) == {"format", "version", "name", "config", "state_dict", "meta", "tensors_sha256"}
    assert all(t.dtype == torch.float32 and t.is_contiguous() for t in blob["state_dict"].values())
    assert os.listdir(path.parent) == ["ihn-1s.pt"]


def test_save_stores_float32_and_owned_storage(tmp_path):
    model = _model().to(torch.float64)
    W.save_weights(tmp_path / "m.pt", model, PRESETS["ihn-1s"], "ihn-1s", {})
    sd = torch.load(tmp_path / "m.pt", weights_only=True)["state_dict"]
    t = next(iter(sd.values()))
    assert t.dtype == torch.float32
    assert t.untyped_storage().nbytes() == t.numel() * 4


def test_flipped_byte_is_a_checksum_mismatch(saved, tmp_path):
    path, sha, _ = saved
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "bad.pt"
    bad.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="checksum mismatch"):
        W.load_weights(bad, expected_sha256=sha)


def _junk(n: int, seed: int = 0) -> bytes:
    """``n`` random bytes that start like neither a zip nor a pickle."""
    g = torch.Generator().manual_seed(seed)
    data = bytearray(torch.randint(0, 256, (n,), generator=g, dtype=torch.uint8).numpy().tobytes())
    data[0] = 0x17
    return bytes(data)


@pytest.mark.parametrize(
    "how", ["truncated", "garbage", "text", "empty", "one byte", "pickle magic", "damaged pickle", "zip"]
)
def test_corrupt_bytes_are_a_weights_error(saved, tmp_path, how):
    path, _, _ = saved
    data = path.read_bytes()
    bad = tmp_path / "bad.pt"
    if how == "zip":  # a zip archive, but not a torch one
        with zipfile.ZipFile(bad, "w") as z:
            z.writestr("hello.txt", "hello")
    else:
        bad.write_bytes(
            {"truncated": data[: len(data) // 3], "garbage": _junk(4096), "text": b"hello world\n" * 100,
             "empty": b"", "one byte": b"\x80", "pickle magic": b"\x80\x02" + _junk(4096)[2:],
             # zeros in the middle of the zip's data.pkl: torch reads it (no CRC check) and chokes
             "damaged pickle": data[:100] + b"\x00" * 64 + data[164:]}[how]
        )
    with pytest.raises(WeightsError) as e:
        W.load_weights(bad)
    assert str(e.value) == f"weights file '{bad}' is corrupt or not an ihn-cli weights file"


def test_junk_is_never_called_a_foreign_pickle(tmp_path):
    # Fed to the weights-only unpickler, most random bytes fail as "unsupported global"; the
    # magic check must call them corrupt instead (this loop hit "refused" ~half the time before).
    bad = tmp_path / "junk.pt"
    for seed in range(20):
        bad.write_bytes(_junk(512, seed))
        with pytest.raises(WeightsError, match="is corrupt or not an ihn-cli weights file"):
            W.load_weights(bad)


def test_legacy_torch_format_still_loads(saved, tmp_path):
    # torch.save's pre-zip format is a plain pickle stream (protocol 2): the magic check lets it through.
    path, _, H_ref = saved
    blob = torch.load(path, map_location="cpu", weights_only=True)
    legacy = tmp_path / "legacy.pt"
    torch.save(blob, legacy, _use_new_zipfile_serialization=False)
    assert legacy.read_bytes()[:2] == b"\x80\x02"
    model, info = W.load_weights(legacy)
    with torch.inference_mode():
        H = model(*_inputs(), iters=3)["H"]
    assert torch.equal(H, H_ref) and info["name"] == "ihn-1s"


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        W.load_weights(tmp_path / "nope.pt")
    with pytest.raises(WeightsError, match="is a directory"):
        W.load_weights(tmp_path)


class _Evil:
    """Unpickling this would create the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("kind", ["torch", "pickle"])
def test_malicious_pickle_is_refused_without_running(tmp_path, kind):
    marker = tmp_path / "PWNED"
    bad = tmp_path / "evil.pt"
    payload = {"format": "ihn-cli-weights", "version": 1, "config": {}, "state_dict": {}, "x": _Evil(marker)}
    if kind == "torch":
        torch.save(payload, bad)
    else:
        bad.write_bytes(pickle.dumps(payload))
    # Sanity: this really is a payload that would run (plain pickle creates the marker) ...
    pickle.loads(pickle.dumps(_Evil(tmp_path / "sanity")))
    assert (tmp_path / "sanity").exists()
    # ... but load_weights refuses it and nothing runs.
    with pytest.raises(WeightsError) as e:
        W.load_weights(bad)
    assert str(e.value) == (
        f"refused to load weights file '{bad}': it holds pickled objects other than tensors"
        " (only ihn-cli weights files are accepted)"
    )
    assert not marker.exists()


def test_not_an_ihn_file(tmp_path):
    p = tmp_path / "sd.pt"
    torch.save(_model().state_dict(), p)  # a bare state_dict, no header
    with pytest.raises(WeightsError, match="is not an ihn-cli weights file"):
        W.load_weights(p)
    torch.save({"format": "ihn-cli-weights", "version": 99, "config": {}, "state_dict": {}}, p)
    with pytest.raises(WeightsError, match="format version 99"):
        W.load_weights(p)


def _save_blob(path, config, sd):
    torch.save({"format": "ihn-cli-weights", "version": 1, "name": "x", "config": config, "state_dict": sd,
                "meta": {}}, path)


def test_other_architecture_is_refused(tmp_path):
    # ihn-2s weights under a config that says 1 scale: the 1/2-scale estimator's keys are unexpected.
    p = tmp_path / "m.pt"
    _save_blob(p, PRESETS["ihn-1s"], _model("ihn-2s").state_dict())
    with pytest.raises(WeightsError) as e:
        W.load_weights(p)
    msg = e.value.message
    assert msg.startswith("weights do not match the architecture: unexpected keys encoder.proj_h.bias, ")
    assert "est2.gma" in msg and "missing" not in msg and msg.endswith(" more)")
    assert e.value.exit_code == 7


def test_renamed_key_and_wrong_shape(tmp_path):
    p = tmp_path / "m.pt"
    sd = dict(_model().state_dict())
    first = next(iter(sd))
    sd["renamed.weight"] = sd.pop(first)
    _save_blob(p, PRESETS["ihn-1s"], sd)
    with pytest.raises(WeightsError) as e:
        W.load_weights(p)
    msg = e.value.message
    assert msg == f"weights do not match the architecture: missing keys {first}; unexpected keys renamed.weight"

    sd = dict(_model().state_dict())
    key = next(k for k, v in sd.items() if v.dim() >= 2)
    shape = list(sd[key].shape)
    sd[key] = torch.zeros(shape[0] + 1, *shape[1:])
    _save_blob(p, PRESETS["ihn-1s"], sd)
    bad_shape = [shape[0] + 1, *shape[1:]]
    with pytest.raises(WeightsError, match=r"wrong shapes \(file vs model\) " + key.replace(".", r"\.")) as e:
        W.load_weights(p)
    assert f"{key} {bad_shape} vs {shape}" in e.value.message


def test_config_with_unknown_keys(tmp_path):
    p = tmp_path / "m.pt"
    _save_blob(p, {**PRESETS["ihn-1s"], "bogus": 1}, _model().state_dict())
    with pytest.raises(WeightsError, match="config with unknown keys: bogus"):
        W.load_weights(p)


def test_registry_names(wdir):
    assert list(W.list_models()) == list(PRESETS)
    with pytest.raises(ModelError) as e:
        W.resolve("ihn-9s")
    assert e.value.message == "unknown model 'ihn-9s'"
    assert e.value.hint == "known: ihn-1s, ihn-2s, ihn-mov-1s, ihn-mov-2s"
    assert e.value.exit_code == 6
    with pytest.raises(ModelError) as e:
        W.load_named("ihn-2s")
    assert e.value.message == "no trained weights for 'ihn-2s' yet"


def test_register_and_load_named(wdir):
    model = _model()
    sha = W.save_weights(wdir / "ihn-1s.pt", model, PRESETS["ihn-1s"], "ihn-1s", {"steps": 1})
    W.register("ihn-1s", file="ihn-1s.pt", sha256=sha, config=PRESETS["ihn-1s"], accuracy={"mace": 3.0})
    path, entry = W.resolve("ihn-1s")
    assert path == wdir / "ihn-1s.pt" and entry["accuracy"] == {"mace": 3.0}
    assert list(W.list_models()) == list(PRESETS)  # order kept, others untouched
    loaded, info = W.load_named("ihn-1s")
    assert info["name"] == "ihn-1s"
    for a, b in zip(loaded.state_dict().values(), model.state_dict().values()):
        assert torch.equal(a, b)
    # The untrained hint now names what is trained.
    with pytest.raises(ModelError) as e:
        W.resolve("ihn-2s")
    assert "trained: ihn-1s" in e.value.hint
    # The registry's sha256 is enforced: replace the file behind its back.
    W.save_weights(wdir / "ihn-1s.pt", _model(seed=1), PRESETS["ihn-1s"], "ihn-1s", {})
    with pytest.raises(WeightsError, match="checksum mismatch"):
        W.load_named("ihn-1s")


def test_bad_registry(wdir):
    (wdir / "registry.json").write_text("{not json")
    with pytest.raises(WeightsError, match="not valid JSON"):
        W.list_models()
    (wdir / "registry.json").unlink()
    with pytest.raises(WeightsError, match="not found"):
        W.list_models()


def test_shipped_registry_lists_the_presets(monkeypatch):
    monkeypatch.delenv("IHN_WEIGHTS_DIR", raising=False)
    models = W.list_models()
    assert list(models) == list(PRESETS)
    for name, entry in models.items():
        assert entry["config"] == PRESETS[name]
        assert set(entry) >= {"file", "sha256", "config", "provenance", "accuracy", "description"}
