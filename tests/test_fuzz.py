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


# ----------------------------------------------------------------------------------------------
# files that are not regular files

NON_REGULAR = ["fifo", "dir", "/dev/null", "/dev/zero", "link-to-fifo", "socket"]


def _non_regular(kind: str, folder: Path) -> str:
    import socket

    if kind.startswith("/dev/"):
        return kind
    path = folder / f"{kind}.png"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "dir":
        path.mkdir()
    elif kind == "link-to-fifo":
        os.mkfifo(folder / "target")
        path.symlink_to(folder / "target")
    else:
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(path))
        s.close()
    return str(path)


class _no_hang:
    """Fail with TimeoutError, instead of hanging for ever, after 60 s in the block."""

    def __enter__(self):
        import signal

        def fail(*_):
            raise TimeoutError("a reader waited on a file that is not a regular file")

        self.old = signal.signal(signal.SIGALRM, fail)
        signal.alarm(60)

    def __exit__(self, *exc):
        import signal

        signal.alarm(0)
        signal.signal(signal.SIGALRM, self.old)


@FUZZ
@given(st.sampled_from(NON_REGULAR),
       st.sampled_from(["read_image", "read_image_reduced", "read_text", "load_weights", "check_weights_file"]))
def test_files_that_are_not_regular_files_are_refused_at_once(tmp_path_factory, kind, reader):
    from ihn_cli.imageio import read_image, read_image_reduced
    from ihn_cli.textfiles import read_text
    from ihn_cli.weightfiles import check_weights_file
    from ihn_cli.weights import load_weights

    path = _non_regular(kind, tmp_path_factory.mktemp("nonreg"))
    fn = {"read_image": read_image, "read_image_reduced": lambda p: read_image_reduced(p, 64),
          "read_text": lambda p: read_text(p, "matrix file"), "load_weights": load_weights,
          "check_weights_file": check_weights_file}[reader]
    with _no_hang():
        out = _typed(fn, path, allowed=(InputError, WeightsError))
    assert isinstance(out, IHNError), (kind, reader)
    assert kind == "/dev/null" or any(w in str(out) for w in ("not a regular file", "is a directory", "socket"))


# ----------------------------------------------------------------------------------------------
# huge declared sizes


def _png_header(w: int, h: int, idat: bytes) -> bytes:
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def _bmp_header(w: int, h: int, tail: bytes) -> bytes:
    import struct

    info = struct.pack("<IiiHHIIiiII", 40, w, h, 1, 24, 0, 0, 2835, 2835, 0, 0)
    return b"BM" + struct.pack("<IHHI", 54 + len(tail), 0, 0, 54) + info + tail


SIDES = st.one_of(st.integers(1, 64), st.integers(10_000, 50_000), st.integers(1 << 20, (1 << 31) - 1))


@FUZZ
@given(st.sampled_from(["png", "bmp", "pfm", "ppm"]), SIDES, SIDES, st.binary(max_size=256))
def test_huge_declared_sizes_are_refused_before_decoding(fmt, w, h, tail):
    import zlib

    from ihn_cli.imageio import MAX_PIXELS, read_image

    if fmt == "png":
        data = _png_header(w, h, zlib.compress(tail))
    elif fmt == "bmp":
        data = _bmp_header(w, h, tail)
    elif fmt == "pfm":
        data = f"PF\n{w} {h}\n-1.0\n".encode() + tail
    else:
        data = f"P6\n{w} {h}\n255\n".encode() + tail
    out = _typed(read_image, data, allowed=(InputError,))
    if w * h > MAX_PIXELS:
        assert isinstance(out, InputError)
    elif not isinstance(out, IHNError):
        assert out.shape[:2] == (h, w)


@FUZZ
@given(st.integers(1, 1 << 20))
def test_files_over_the_byte_limit_are_refused_from_their_size(tmp_path_factory, extra):
    from ihn_cli.imageio import MAX_IMAGE_BYTES, read_image

    path = tmp_path_factory.mktemp("big") / "big.png"
    with open(path, "wb") as f:
        f.write(SEEDS["png"])
        f.truncate(MAX_IMAGE_BYTES + extra)  # sparse: no disk, and never read
    out = _typed(read_image, path, allowed=(InputError,))
    assert isinstance(out, InputError) and f"more than the limit of {MAX_IMAGE_BYTES} bytes" in str(out)


# ----------------------------------------------------------------------------------------------
# float formats

FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                   st.floats(-1e6, 1e6, width=32), st.floats(0, 1, width=32))


@FUZZ
@given(st.integers(2, 12), st.integers(2, 12), st.sampled_from([1, 3]), st.lists(FLOATS, min_size=1, max_size=16),
       st.sampled_from([".pfm", ".tiff"]))
def test_float_images_read_as_uint16(h, w, c, values, ext):
    from ihn_cli.imageio import read_image

    a = np.resize(np.array(values, np.float32), (h, w, c))
    if c == 1:
        a = a[:, :, 0]  # gray
    ok, buf = cv2.imencode(ext, a)
    if not ok:
        return
    out = _typed(read_image, buf.tobytes(), allowed=(InputError,))
    if isinstance(out, IHNError):
        return
    assert out.dtype == np.uint16 and out.shape == a.shape
    rgb = a[:, :, ::-1] if a.ndim == 3 else a  # OpenCV wrote `a` as BGR; read_image gives RGB
    assert (out[~np.isfinite(rgb)] == 0).all()


@FUZZ
@given(st.lists(FLOATS, min_size=1, max_size=64), st.integers(1, 64))
def test_float_to_uint16_matches_the_plain_formula(values, block):
    from ihn_cli import decoding

    a = np.array(values, np.float32).reshape(-1, 1)
    old = decoding._BLOCK_ELEMENTS
    decoding._BLOCK_ELEMENTS = block  # several blocks even for a small array
    try:
        out = decoding._to_integer_image(a)
    finally:
        decoding._BLOCK_ELEMENTS = old
    finite = np.isfinite(a)
    f = a[finite].astype(np.float64)
    lo, hi = (f.min(), f.max()) if f.size else (0.0, 0.0)
    if lo >= 0 and hi <= 1:
        want = np.round(a.astype(np.float64) * 65535)
    elif hi <= lo:
        want = np.zeros(a.shape)
    else:
        want = np.round((a.astype(np.float64) - lo) * (65535.0 / (hi - lo)))
    want[~finite] = 0
    assert np.array_equal(out, np.clip(want, 0, 65535).astype(np.uint16))


# ----------------------------------------------------------------------------------------------
# tampered caches of optimised graphs


@pytest.fixture(scope="module")
def pristine_cache(tmp_path_factory):
    """The shipped ihn-1s and ihn-2s graphs, a cache folder holding both optimised (with their
    records), and ihn-1s's answer on one pair without any cache."""
    pytest.importorskip("onnxruntime")
    from ihn_cli.engine import OnnxEngine
    from ihn_cli.weights import resolve_onnx

    graphs = [resolve_onnx(name) for name in ("ihn-1s", "ihn-2s")]
    if None in graphs:
        pytest.skip("no shipped ONNX graphs")
    one, two = (g[0] for g in graphs)
    src = np.random.default_rng(0).random((1, 3, 128, 128), dtype=np.float32)
    pair = (src, np.roll(src, 3, axis=3))
    cache = tmp_path_factory.mktemp("pristine")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("IHN_CACHE_DIR", "")
        want = OnnxEngine(one).run(*pair, 6, 1)[0]
        mp.setenv("IHN_CACHE_DIR", str(cache))
        OnnxEngine(two)
        [two_graph] = [p.name for p in cache.iterdir() if p.suffix == ".onnx"]
        OnnxEngine(one)
    [one_graph] = [p.name for p in cache.iterdir() if p.suffix == ".onnx" and p.name != two_graph]
    return one, cache, one_graph, two_graph, pair, want


TAMPER = ["random bytes", "mutated", "other graph", "record removed", "record of the other", "empty", "record junk"]


@settings(max_examples=min(EXAMPLES, 6), deadline=None, derandomize="IHN_FUZZ_EXAMPLES" not in os.environ,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@pytest.mark.slow
@given(st.sampled_from(TAMPER), st.binary(min_size=1, max_size=64), st.integers(0, 10_000))
def test_a_tampered_cache_is_never_used(pristine_cache, tmp_path_factory, monkeypatch, how, junk, at):
    import shutil

    from ihn_cli.engine import OnnxEngine

    one, pristine, one_graph, two_graph, pair, want = pristine_cache
    cache = tmp_path_factory.mktemp("cache") / "c"
    shutil.copytree(pristine, cache)
    graph, other = cache / one_graph, cache / two_graph
    record = graph.with_name(graph.name + ".sha256")
    if how == "random bytes":
        graph.write_bytes(junk)
    elif how == "mutated":
        data = bytearray(graph.read_bytes())
        data[at % len(data)] ^= 0xFF
        graph.write_bytes(bytes(data))
    elif how == "other graph":
        graph.write_bytes(other.read_bytes())
    elif how == "record removed":
        record.unlink()
    elif how == "record of the other":
        graph.write_bytes(other.read_bytes())
        record.write_bytes(other.with_name(other.name + ".sha256").read_bytes())
    elif how == "empty":
        graph.write_bytes(b"")
    else:
        record.write_bytes(junk)
    monkeypatch.setenv("IHN_CACHE_DIR", str(cache))
    e = OnnxEngine(one)
    assert e.graph_from == "saved" and e.meta["ihn_name"] == "ihn-1s" and e.scales == 1
    assert np.array_equal(e.run(*pair, 6, 1)[0], want)


# ----------------------------------------------------------------------------------------------
# training hyperparameters

HYPER = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
                  st.sampled_from(["nan", "inf", "-inf", "1e300", "-0", "abc", "", "1e-320"]))


@FUZZ
@given(st.sampled_from(["--lr", "--weight-decay", "--alpha", "--iters", "--arch dim", "--arch radius",
                        "--arch image_size"]), HYPER)
def test_training_options_are_finite_and_in_range_or_a_usage_error(option, value):
    import math

    import click

    from ihn_cli.cli.train import train

    text = str(value)
    if option.startswith("--arch"):
        args = ["--arch", f"{option.split()[1]}={text}"]
    else:
        args = [option, text]
    try:
        ctx = train.make_context("train", ["data", *args])
    except click.UsageError as e:  # BadParameter included: exit code 2
        assert e.exit_code == 2
        return
    p = ctx.params
    assert all(math.isfinite(p[k]) for k in ("lr", "weight_decay", "alpha"))
    assert p["lr"] > 0 and p["weight_decay"] >= 0 and 0 <= p["alpha"] <= 1 and 1 <= p["iters"] <= 32
    if p["arch"]:
        from ihn_cli.cli.train import _parse_arch

        try:
            _parse_arch(p["arch"])
        except click.UsageError as e:
            assert e.exit_code == 2
