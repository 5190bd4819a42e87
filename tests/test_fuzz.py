"""Fuzzing the readers: random bytes and mutated real files give a result or a typed IHNError
with its exit code, never another exception.

Each property runs ``IHN_FUZZ_EXAMPLES`` examples (default 25, a few seconds in all); set it
higher for a longer search, e.g. ``IHN_FUZZ_EXAMPLES=2000 python -m pytest tests/test_fuzz.py``.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from cli_support import make_weights, textured
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ihn_cli.errors import IHNError, InputError, MatrixError, WeightsError

EXAMPLES = int(os.environ.get("IHN_FUZZ_EXAMPLES", "25"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize="IHN_FUZZ_EXAMPLES" not in os.environ,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
EXIT_CODES = {1, 3, 4, 5, 6, 7, 8, 9}
ROOT = Path(__file__).resolve().parent.parent


def _typed(fn, *args, allowed=(IHNError,), **kw):
    """Run ``fn``; an IHNError (of the ``allowed`` kinds) is fine, anything else fails the test."""
    try:
        return fn(*args, **kw)
    except allowed as e:
        assert type(e).exit_code in EXIT_CODES and str(e) and "\n" not in str(e)
        return e


def _encoded(img: np.ndarray, ext: str) -> bytes:
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


SEEDS = {
    "jpg": (ROOT / "examples" / "coffee_src.jpg").read_bytes()[:60_000] if (ROOT / "examples").is_dir()
    else _encoded(textured(0, 96, 64), ".jpg"),
    "png": _encoded(textured(1, 96, 64), ".png"),
    "png16": _encoded((textured(2, 48, 32).astype(np.uint16) * 257), ".png"),
    "tiff": _encoded(textured(3, 48, 32), ".tiff"),
    "webp": _encoded(textured(4, 48, 32), ".webp"),
    "bmp": _encoded(textured(5, 24, 16), ".bmp"),
}


@st.composite
def mutated(draw, seeds: dict):
    """One of ``seeds`` with a few bytes replaced, a slice removed or repeated, or cut short."""
    data = bytearray(seeds[draw(st.sampled_from(sorted(seeds)))])
    for _ in range(draw(st.integers(0, 6))):
        kind = draw(st.sampled_from(["byte", "cut", "drop", "repeat", "zero"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if kind == "byte":
            data[i] = draw(st.integers(0, 255))
        elif kind == "cut":
            del data[i:]
        elif kind == "drop":
            del data[i:i + draw(st.integers(1, 64))]
        elif kind == "repeat":
            data[i:i] = data[i:i + draw(st.integers(1, 64))]
        else:
            data[i:i + 64] = bytes(len(data[i:i + 64]))
    return bytes(data)


# ----------------------------------------------------------------------------------------------
# images


@FUZZ
@given(st.one_of(st.binary(max_size=2048), mutated(SEEDS)))
def test_read_image_result_or_input_error(data):
    from ihn_cli.imageio import MIN_SIZE, read_image, read_image_reduced

    out = _typed(read_image, data, allowed=(InputError,))
    if not isinstance(out, IHNError):
        assert out.dtype in (np.uint8, np.uint16) and out.ndim in (2, 3)
        assert min(out.shape[:2]) >= MIN_SIZE and (out.ndim == 2 or out.shape[2] in (3, 4))
    reduced = _typed(read_image_reduced, data, 16, allowed=(InputError,))
    if not isinstance(reduced, IHNError):
        img, wh = reduced
        assert max(img.shape[:2]) <= 16 and len(wh) == 2


# ----------------------------------------------------------------------------------------------
# weights and checkpoints


@pytest.fixture(scope="module")
def weights_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "w.pt"
    make_weights(path)
    return path.read_bytes()


@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory):
    from ihn_cli.train import CKPT_FORMAT
    from ihn_cli.weights import tensors_sha256

    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters())
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=10)
    state = model.state_dict()
    buf = io.BytesIO()
    torch.save({"format": CKPT_FORMAT, "model": state, "model_sha256": tensors_sha256(state),
                "opt": opt.state_dict(), "sched": sched.state_dict(), "step": 3, "torch_rng": torch.get_rng_state()},
               buf)
    return buf.getvalue()


@FUZZ
@given(data=st.data())
def test_load_weights_result_or_weights_error(weights_bytes, tmp_path_factory, data):
    from ihn_cli.weights import load_weights

    blob = data.draw(st.one_of(st.binary(max_size=512), mutated({"w": weights_bytes})))
    path = tmp_path_factory.mktemp("w") / "w.pt"
    path.write_bytes(blob)
    _typed(load_weights, path, allowed=(WeightsError,))


@FUZZ
@given(data=st.data())
def test_load_checkpoint_result_or_weights_error(checkpoint_bytes, tmp_path_factory, data):
    from ihn_cli.train import load_checkpoint

    blob = data.draw(st.one_of(st.binary(max_size=512), mutated({"c": checkpoint_bytes})))
    path = tmp_path_factory.mktemp("c") / "checkpoint.pt"
    path.write_bytes(blob)
    out = _typed(load_checkpoint, str(path), allowed=(WeightsError,))
    if not isinstance(out, IHNError):
        assert isinstance(out["model"], dict) and isinstance(out["step"], int)


# ----------------------------------------------------------------------------------------------
# matrices and ground-truth files

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["homography", "target_size", "source_size", "error", "x"]), inner, max_size=4),
    max_leaves=24,
)
MATRIX_SEEDS = {
    "align": b'{"homography": [[1.02, 0.01, 3.5], [0.0, 0.98, -2.0], [1e-05, 0.0, 1.0]], "target_size": [64, 48]}',
    "list": b"[[1, 0, 0], [0, 1, 0], [0, 0, 1]]",
    "ndjson": b'{"line": 1, "homography": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}\n{"line": 2, "error": "x"}\n',
    "plain": b"1 0 0\n0 1 0\n0 0 1  # identity\n",
    "xml": b'<?xml version="1.0"?>\n<opencv_storage>\n<H type_id="opencv-matrix"><rows>3</rows><cols>3</cols>'
           b"<dt>d</dt><data>1. 0. 0. 0. 1. 0. 0. 0. 1.</data></H>\n</opencv_storage>\n",
    "yaml": b"%YAML:1.0\n---\nH: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\n",
}


def _texts():
    import json

    return st.one_of(
        st.text(max_size=200),
        JSON_VALUES.map(lambda v: json.dumps(v)),
        mutated(MATRIX_SEEDS).map(lambda b: b.decode("utf-8", errors="replace")),
        st.integers(1, 3000).map(lambda n: "[" * n + "]" * n),
    )


@FUZZ
@given(_texts())
def test_parse_matrix_result_or_matrix_error(text):
    from ihn_cli.homography_files import parse_matrix

    out = _typed(parse_matrix, text, allowed=(MatrixError,))
    if not isinstance(out, IHNError):
        H, sizes = out
        assert H.shape == (3, 3) and np.isfinite(H).all()


@FUZZ
@given(st.one_of(st.binary(max_size=300), mutated(MATRIX_SEEDS), _texts().map(lambda t: t.encode("utf-8"))),
       st.sampled_from([".txt", ".json", ".xml", ".yml", ""]))
def test_ground_truth_readers_result_or_typed_error(tmp_path_factory, data, ext):
    from ihn_cli.homography_files import read_homography

    path = tmp_path_factory.mktemp("gt") / f"H1to2{ext}"
    path.write_bytes(data)
    out = _typed(read_homography, path, allowed=(InputError, MatrixError))
    if not isinstance(out, IHNError):
        assert out.shape == (3, 3) and np.isfinite(out).all()


@FUZZ
@given(st.binary(max_size=400), st.integers(1, 64))
def test_gt_list_result_or_typed_error(tmp_path_factory, data, _):
    from ihn_cli.evaluate import read_gt_list

    path = tmp_path_factory.mktemp("gtl") / "list.txt"
    path.write_bytes(data)
    _typed(read_gt_list, path, allowed=(IHNError,))


# ----------------------------------------------------------------------------------------------
# batch lines

BATCH_BYTES = st.lists(
    st.one_of(
        st.binary(max_size=80),
        st.sampled_from([b"a.png\tb.png", b"a.png\tb.png\tout.png", b"# c", b"", b"\r", b"a\xffb\tc", b"a\x00\tb",
                         b"-\tb.png", b"a.png\t", b"x" * 300]),
    ),
    max_size=12,
).map(lambda parts: b"\n".join(parts))


@FUZZ
@given(BATCH_BYTES, st.integers(8, 64))
def test_batch_lines_parse_to_records(data, max_bytes):
    from ihn_cli.cli._batch import IDLE, parse_line, read_lines

    items = [x for x in read_lines(io.BytesIO(data), max_bytes, None) if x is not IDLE]
    lines = data.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    assert [n for n, _, _ in items] == list(range(1, len(lines) + 1))
    for (n, raw, length), line in zip(items, lines):
        assert length == len(line)
        assert raw == (line if len(line) <= max_bytes else None) or (raw is None and len(line) > max_bytes)
        entry = parse_line(n, raw, length)  # never raises
        if entry is not None:
            assert entry["line"] == n and (("error" in entry) or (entry["source"] and entry["target"]))


def test_found_by_fuzzing_an_xml_file_without_nodes(tmp_path):
    """cv2.FileStorage opens a blank .xml and then fails on asking for its keys."""
    from ihn_cli.homography_files import read_homography

    path = tmp_path / "H.xml"
    path.write_bytes(b"\r")
    with pytest.raises(MatrixError, match="is empty|has no 3x3 matrix|not a valid OpenCV FileStorage"):
        read_homography(path)
