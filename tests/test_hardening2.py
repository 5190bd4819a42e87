"""Hostile input, second round: bounded reads, files that are not regular files, the output size,
odd formats, and the CLI edge (stdout closed or full, Ctrl-C while starting). Training's
refusals are in test_hardening_train.py."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_support import ihn, make_pair, make_weights, textured

import ihn_cli
from ihn_cli.errors import InputError, WeightsError

ROOT = Path(__file__).resolve().parent.parent
SRC = str(Path(ihn_cli.__file__).resolve().parent.parent)  # the package under test, for subprocesses
MAX_IMAGE_BYTES = 1 << 30  # ihn_cli.MAX_IMAGE_BYTES, as the docs state it


@pytest.fixture()
def no_hang():
    """Fail the test, instead of hanging for ever, when it takes more than 60 s."""

    def fail(*_):
        raise TimeoutError("the test hung")

    old = signal.signal(signal.SIGALRM, fail)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


@pytest.fixture()
def here(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    make_pair(tmp_path)
    return tmp_path


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("weights") / "tiny-1s.pt")
    make_weights(path)
    return path


def _jpeg_padded(path: Path, size: int) -> None:
    """A small JPEG followed by zeros up to ``size`` bytes (a sparse file: no disk used)."""
    ok, buf = cv2.imencode(".jpg", textured(0))
    with open(path, "wb") as f:
        f.write(buf.tobytes())
        f.truncate(size)


def _run(args, **kw):
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, *args], env=env, capture_output=True, timeout=120, **kw)


# ----------------------------------------------------------------------------------------------
# bounded reads, files that are not regular files


def test_an_image_over_the_byte_limit_is_refused_from_its_size(tmp_path):
    from ihn_cli.imageio import read_image

    big = tmp_path / "padded.jpg"
    _jpeg_padded(big, MAX_IMAGE_BYTES + 1)
    with pytest.raises(InputError, match=r"1073741825 bytes \(1 GiB\), more than the limit of 1073741824 bytes"):
        read_image(big)


def test_standard_input_is_read_up_to_the_limit_only(monkeypatch):
    from ihn_cli.textfiles import read_stdin_limited

    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"x" * 5000)))
    with pytest.raises(InputError, match="more than the limit of 4096 bytes"):
        read_stdin_limited("image from standard input", 4096)
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"x" * 4096)))
    assert len(read_stdin_limited("image from standard input", 4096)) == 4096


def test_text_and_weights_files_over_their_limits_are_refused_from_their_size(tmp_path):
    from ihn_cli.textfiles import read_text
    from ihn_cli.weights import load_weights

    for name, size in (("H.json", (64 << 20) + 1), ("w.pt", MAX_IMAGE_BYTES + 1)):
        with open(tmp_path / name, "wb") as f:
            f.truncate(size)  # sparse
    with pytest.raises(InputError, match=r"cannot read matrix file '.*H.json': 67108865 bytes \(64 MiB\), more "
                                         r"than the limit of 67108864 bytes \(64 MiB\)"):
        read_text(tmp_path / "H.json", "matrix file")
    with pytest.raises(WeightsError, match=r"cannot read weights file '.*w.pt': 1073741825 bytes \(1 GiB\), more "
                                           r"than the limit of 1073741824 bytes"):
        load_weights(tmp_path / "w.pt")


def test_fifos_and_devices_are_refused_not_waited_on(tmp_path, no_hang):
    from ihn_cli.imageio import read_image, read_image_reduced
    from ihn_cli.textfiles import read_text
    from ihn_cli.weights import load_weights

    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match=r"it is a FIFO \(named pipe\), not a regular file \(to read a stream, give '-'"):
        read_image(fifo)
    with pytest.raises(InputError, match="it is a character device, not a regular file"):
        read_image_reduced("/dev/zero", 256)
    with pytest.raises(InputError, match=r"cannot read matrix file '.*pipe.png': it is a FIFO"):
        read_text(fifo, "matrix file")
    with pytest.raises(WeightsError, match=r"cannot read weights file '.*pipe.png': it is a FIFO"):
        load_weights(fifo)


def test_warp_refuses_a_fifo_matrix(here, no_hang):
    os.mkfifo("H.json")
    r = ihn(["warp", "a.png", "--matrix", "H.json", "-o", "w.png"])
    assert r.exit_code == 3 and "it is a FIFO (named pipe)" in r.stderr and not (here / "w.png").exists()


def test_an_onnx_weights_file_that_is_not_one_is_exit_7(here, no_hang):
    from ihn_cli.weights import resolve_onnx

    Path("dir.onnx").mkdir()
    Path("empty.onnx").write_bytes(b"")
    Path("random.onnx").write_bytes(np.random.default_rng(0).bytes(3000))
    os.mkfifo("pipe.onnx")
    cases = {"missing.onnx": "ONNX graph 'missing.onnx' not found", "dir.onnx": "is a directory",
             "empty.onnx": "is empty", "random.onnx": "cannot load ONNX file", "pipe.onnx": "it is a FIFO"}
    graph = resolve_onnx("ihn-1s")
    if graph is not None:
        Path("cut.onnx").write_bytes(graph[0].read_bytes()[:5000])
        cases["cut.onnx"] = "cannot load ONNX file"
    for name, message in cases.items():
        r = ihn(["align", "a.png", "b.png", "--weights", name])
        assert r.exit_code == 7 and message in r.stderr, (name, r.stderr)


def test_a_batch_with_every_bad_kind_answers_each_line_in_order(here, weights, no_hang):
    os.mkfifo("pipe.png")
    _jpeg_padded(here / "padded.jpg", MAX_IMAGE_BYTES + 1)
    cv2.imwrite("narrow.png", np.zeros((3, 20000), np.uint8))
    cv2.imwrite("float.tif", textured(2).astype(np.float32) / 255)
    lines = ["a.png\tb.png", "pipe.png\tb.png", "a.png\t/dev/zero", "padded.jpg\tb.png", "narrow.png\tb.png",
             "float.tif\tb.png", "b.png\ta.png"]
    Path("pairs.tsv").write_text("\n".join(lines) + "\n")
    r = ihn(["align", "--weights", weights, "--iters", 2, "--refine", "none", "--passes", 1, "--batch", "pairs.tsv"])
    recs = [json.loads(line) for line in r.stdout.splitlines()]
    assert r.exit_code == 1 and [rec["line"] for rec in recs] == list(range(1, 8))
    assert [("homography" in rec) for rec in recs] == [True, False, False, False, False, True, True]
    assert "FIFO (named pipe)" in recs[1]["error"] and "character device" in recs[2]["error"]
    assert "more than the limit of 1073741824 bytes" in recs[3]["error"]
    assert "20000x3 pixels" in recs[4]["error"]


# ----------------------------------------------------------------------------------------------
# the output size


def test_the_output_size_has_the_inputs_pixel_limit(here):
    from ihn_cli.render import warp_image

    Path("H.json").write_text("[[1, 0, 0], [0, 1, 0], [0, 0, 1]]")
    r = ihn(["warp", "a.png", "--matrix", "H.json", "--size", "32767x32767", "-o", "w.png"])
    assert r.exit_code == 2 and "1073676289 pixels, more than the limit of 100000000" in r.stderr
    with pytest.raises(InputError, match="more than the limit of 100000000"):
        warp_image(textured(0), np.eye(3), (20000, 20000))
    assert not (here / "w.png").exists()


# ----------------------------------------------------------------------------------------------
# formats


def test_a_float32_rgb_tiff_is_read(tmp_path):
    from ihn_cli.imageio import read_image

    rgb = textured(3).astype(np.float32) / 255
    cv2.imwrite(str(tmp_path / "f.tif"), rgb[:, :, ::-1])
    img = read_image(tmp_path / "f.tif")
    assert img.dtype == np.uint16 and img.shape == rgb.shape
    assert np.array_equal(img, np.round(rgb.astype(np.float64) * 65535).astype(np.uint16))


def test_float_images_are_converted_in_blocks(monkeypatch):
    import tracemalloc

    from ihn_cli import decoding

    monkeypatch.setattr(decoding, "_BLOCK_ELEMENTS", 1 << 16, raising=False)
    rng = np.random.default_rng(0)
    a = rng.uniform(-5, 20, (600, 700, 3)).astype(np.float32)
    a[0, 0, 0], a[1, 1, 1] = np.nan, np.inf
    tracemalloc.start()
    try:
        out = decoding._to_integer_image(a)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < a.nbytes  # the uint16 answer (half the input) and a small block, not float64 copies
    finite = a[np.isfinite(a)]
    lo, hi = float(finite.min()), float(finite.max())
    want = np.round((a.astype(np.float64) - lo) * (65535.0 / (hi - lo)))
    want[~np.isfinite(a)] = 0
    assert np.array_equal(out, want.astype(np.uint16)) and out[0, 0, 0] == 0 and out[1, 1, 1] == 0


def test_running_out_of_memory_while_decoding_is_an_input_error(monkeypatch, tmp_path):
    from ihn_cli import decoding, imageio

    cv2.imwrite(str(tmp_path / "a.png"), textured(0))

    def no_memory(*a, **kw):
        raise MemoryError()

    monkeypatch.setattr(decoding, "_decode_full", no_memory)
    with pytest.raises(InputError, match="too large to decode in the memory available"):
        imageio.read_image(tmp_path / "a.png")


def test_opencv_formats_have_the_pixel_limit_too():
    from ihn_cli.imageio import read_image

    # A PFM whose header declares more than 100 Mpx (and holds a few bytes).
    with pytest.raises(InputError, match="too large|truncated|not an image"):
        read_image(b"PF\n20000 20000\n-1.0\n" + bytes(1000))
    assert os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] == "100000000"


def test_a_very_narrow_image_is_refused_with_its_own_size(tmp_path):
    from ihn_cli.imageio import read_image_reduced

    cv2.imwrite(str(tmp_path / "n.png"), np.zeros((3, 20000), np.uint8))
    with pytest.raises(InputError, match=r"'.*n.png' is too narrow: 20000x3 pixels shrink to 2048x1"):
        read_image_reduced(tmp_path / "n.png", 2048)


def test_a_byte_order_mark_in_matrix_json_is_accepted(here):
    from ihn_cli.homography_files import parse_matrix

    H, _ = parse_matrix("\ufeff[[1, 0, 2], [0, 1, 0], [0, 0, 1]]")
    assert H[0, 2] == 2
    Path("H.json").write_bytes(b"\xef\xbb\xbf[[1, 0, 0], [0, 1, 0], [0, 0, 1]]")
    assert ihn(["warp", "a.png", "--matrix", "H.json", "-o", "w.png"]).exit_code == 0


# ----------------------------------------------------------------------------------------------
# names and registry entries


def test_an_empty_model_name_is_unknown(here):
    r = ihn(["align", "a.png", "b.png", "--model", ""])
    assert r.exit_code == 6 and r.stderr.startswith("Error: unknown model ''")


def test_a_registry_sha256_that_is_not_a_string_is_exit_7(tmp_path, monkeypatch):
    from ihn_cli.weights import read_registry

    monkeypatch.setenv("IHN_WEIGHTS_DIR", str(tmp_path))
    for key, value in (("sha256", 12), ("file", ["m.pt"])):
        entry = {"file": "m.pt", "sha256": "0" * 64, key: value}
        (tmp_path / "registry.json").write_text(json.dumps({"models": {"m": entry}}))
        with pytest.raises(WeightsError, match=f"entry 'm': \"{key}\" is not a string"):
            read_registry()


def test_text_output_keeps_a_name_with_a_newline_on_its_line(here):
    make_weights(here / "w.pt", name="two\nlines")
    r = ihn(["align", "a.png", "b.png", "--weights", "w.pt", "--format", "text", "--refine", "none"])
    assert r.exit_code == 0
    [model] = [line for line in r.stdout.splitlines() if line.startswith("model")]
    assert "two\\nlines" in model and not any(line.startswith("lines") for line in r.stdout.splitlines())


# ----------------------------------------------------------------------------------------------
# videos


def test_a_garbage_video_is_one_line_on_stderr(tmp_path):
    bad = tmp_path / "garbage.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + np.random.default_rng(0).bytes(4000))
    r = _run(["-m", "ihn_cli", "align", "--sequence", str(bad), "--refine", "none"])
    assert r.returncode == 3 and r.stderr.decode() == f"Error: cannot open video '{bad}'\n"


def test_a_fifo_video_is_refused(tmp_path, no_hang):
    from ihn_cli.sequence import read_frames

    os.mkfifo(tmp_path / "v.mp4")
    with pytest.raises(InputError, match="it is a FIFO"):
        next(read_frames(tmp_path / "v.mp4"))


# ----------------------------------------------------------------------------------------------
# the onnx engine's cache


def _onnx_or_skip():
    pytest.importorskip("onnxruntime")
    from ihn_cli.weights import resolve_onnx

    one, two = resolve_onnx("ihn-1s"), resolve_onnx("ihn-2s")
    if one is None or two is None:
        pytest.skip("no shipped ONNX graphs")
    return one[0], two[0]


def test_a_cached_graph_replaced_by_another_is_not_used(tmp_path, monkeypatch):
    from ihn_cli.engine import OnnxEngine

    one, two = _onnx_or_skip()
    cache = tmp_path / "cache"
    monkeypatch.setenv("IHN_CACHE_DIR", str(cache))
    assert OnnxEngine(one).graph_from == "saved"
    [cached] = [p for p in cache.iterdir() if p.suffix == ".onnx"]
    shutil.copyfile(two, cached)  # another model's graph where ihn-1s's optimised one was
    e = OnnxEngine(one)
    assert e.graph_from == "saved" and e.scales == 1 and e.meta["ihn_name"] == "ihn-1s"
    assert OnnxEngine(one).graph_from == "cached"


def test_a_cache_folder_that_cannot_be_used_only_costs_the_optimisation(tmp_path, monkeypatch):
    from ihn_cli.engine import OnnxEngine

    one, _ = _onnx_or_skip()
    monkeypatch.setenv("IHN_CACHE_DIR", str(tmp_path / ("x" * 300)))  # a name part over 255 bytes
    assert OnnxEngine(one).graph_from == "optimised"
    # A folder that cannot be searched (chmod 600; root searches it anyway, so the refusal is faked).
    import pathlib

    monkeypatch.setenv("IHN_CACHE_DIR", str(tmp_path / "cache"))
    real = pathlib.Path.is_file

    def is_file(p):
        if p.parent == tmp_path / "cache":
            raise PermissionError(13, "Permission denied")
        return real(p)

    monkeypatch.setattr(pathlib.Path, "is_file", is_file)
    assert OnnxEngine(one).graph_from in ("optimised", "saved")


def test_an_onnx_graph_whose_metadata_contradicts_it_is_exit_7(here):
    onnx = pytest.importorskip("onnx")
    one, _ = _onnx_or_skip()
    model = onnx.load(str(one))
    for p in model.metadata_props:
        if p.key == "ihn_scales":
            p.value = "2"
    onnx.save(model, "edited.onnx")
    r = ihn(["align", "a.png", "b.png", "--weights", "edited.onnx", "--refine", "none"])
    assert r.exit_code == 7 and "contradicts itself: ihn_scales 2, config scales 1" in r.stderr


# ----------------------------------------------------------------------------------------------
# the CLI edge: stdout, Ctrl-C


def test_a_closed_stdout_is_one_line_and_exit_4(tmp_path):
    r = _run(["-m", "ihn_cli", "models"], preexec_fn=lambda: os.close(1))
    assert r.returncode == 4 and r.stderr.decode() == "Error: cannot write standard output: it is closed\n"
    a, b = make_pair(tmp_path)
    Path(tmp_path / "H.json").write_text("[[1, 0, 0], [0, 1, 0], [0, 0, 1]]")
    r = _run(["-m", "ihn_cli", "warp", a, "--matrix", str(tmp_path / "H.json"), "-o", str(tmp_path / "w.png")],
             preexec_fn=lambda: os.close(1))
    assert r.returncode == 0 and r.stderr == b"" and (tmp_path / "w.png").exists()  # it prints nothing


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full here")
def test_a_full_stdout_is_one_line_and_exit_4():
    for args in (["models"], ["--help"]):
        with open("/dev/full", "w") as full:
            r = subprocess.run([sys.executable, "-m", "ihn_cli", *args], stdout=full, stderr=subprocess.PIPE,
                               env={**os.environ, "PYTHONPATH": SRC}, timeout=120)
        assert r.returncode == 4, args
        assert r.stderr.decode() == "Error: cannot write standard output: No space left on device\n"


def test_ctrl_c_while_the_cli_loads_is_one_line_and_130():
    # Ctrl-C arrives while click is being imported (a finder on the import path sends it).
    script = """
import os, signal, sys
class Interrupt:
    def find_spec(self, name, path=None, target=None):
        if name == "click":
            os.kill(os.getpid(), signal.SIGINT)
        return None
sys.meta_path.insert(0, Interrupt())
sys.argv = ["ihn", "models"]
from ihn_cli.cli import run
run()
"""
    r = _run(["-c", script])
    assert r.returncode == 130 and r.stderr.decode() == "Error: interrupted\n"


def test_importing_the_cli_leaves_the_programs_ctrl_c_handler():
    script = "import signal; import ihn_cli.cli; print(signal.getsignal(signal.SIGINT) is signal.default_int_handler)"
    assert _run(["-c", script]).stdout == b"True\n"


# ----------------------------------------------------------------------------------------------
# the documented limits


def test_the_limits_in_docs_are_the_codes():
    from ihn_cli import limits
    from ihn_cli.cli import _batch
    from ihn_cli.cli.align import align
    from ihn_cli.cli.train import train

    section = (ROOT / "docs" / "reliability.md").read_text().split("## Limits\n", 1)[1].split("\n## ", 1)[0]
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in section.splitlines()
            if line.startswith("| ") and not line.startswith("| what")}
    assert rows["pixels of an image read"] == f"{limits.MAX_PIXELS:,}"
    assert rows["pixels of an image written: `ihn warp --size`, a matrix's `target_size`"] == \
        f"{limits.MAX_PIXELS:,}, each side at most {limits.MAX_OUTPUT_SIDE}"
    assert rows["bytes read from an image file or from standard input"] == f"1 GiB ({limits.MAX_IMAGE_BYTES} bytes)"
    assert rows["bytes read from a matrix, ground-truth or list file"] == f"64 MiB ({limits.MAX_TEXT_BYTES} bytes)"
    assert rows["bytes read from a weights file, checkpoint or ONNX graph"] == \
        f"1 GiB ({limits.MAX_WEIGHTS_BYTES} bytes)"
    assert rows["one batch line"] == f"{_batch.MAX_LINE_BYTES} bytes"
    assert rows["decoded pixels in one batch chunk"] == f"{_batch.CHUNK_BYTES >> 20} MB"
    assert rows["waiting for the other processes of `ihn train` with `WORLD_SIZE` > 1"] == \
        f"{limits.RENDEZVOUS_TIMEOUT_S} s"
    assert rows["iterations per scale, `ihn align --iters`"] == str(limits.MAX_ITERS)
    assert rows["iterations per scale, `ihn train --iters`"] == str(limits.MAX_TRAIN_ITERS)
    assert [p.type.max for p in align.params if p.name == "iters"] == [limits.MAX_ITERS]
    assert [p.type.max for p in train.params if p.name == "iters"] == [limits.MAX_TRAIN_ITERS]


def test_an_opencv_matrix_without_cols_is_refused_without_harm(tmp_path):
    """Found by fuzzing: OpenCV's FileNode.mat() on such a map corrupts the heap (an abort), so the
    reader takes the map's entries itself. Run in a child process: a corrupted heap would kill it."""
    bad = tmp_path / "H.yml"
    bad.write_bytes(b"%YAML:1.0\n---\nH: !!opencv-matrix\n   rows: 3\n   cXls: 3\n   dt: d\n"
                    b"   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\n")
    script = f"""
from ihn_cli.errors import MatrixError
from ihn_cli.homography_files import read_homography
for _ in range(200):
    try:
        read_homography({str(bad)!r})
    except MatrixError as e:
        message = str(e)
print(message)
"""
    r = _run(["-c", script])
    assert r.returncode == 0 and r.stdout.decode().endswith("has no 3x3 matrix\n"), r.stderr[-500:]
