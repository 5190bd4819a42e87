"""Hostile input at the CLI edge: batch lines no line can stop, outputs checked before the work,
signals, one-line usage errors."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
from cli_support import ihn, make_pair, make_weights, textured

LONG = "/tmp/" + "0" * 300 + ".png"  # one name of 300 characters: ENAMETOOLONG


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("weights") / "tiny-1s.pt")
    make_weights(path, "ihn-1s", name="tiny-1s")
    return path


@pytest.fixture()
def pair(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    make_pair(tmp_path)
    return "a.png", "b.png"


def _batch(weights, *args, input=None):
    return ihn(["align", "--weights", weights, "--iters", 2, "--refine", "none", "--passes", 1, "--batch", *args],
               input=input)


def test_batch_file_bad_bytes_each_line_its_own_error(pair, weights):
    big = b"x" * (1 << 20)  # longer than a line may be: skipped, never echoed
    lines = [
        b"a.png\tb.png",
        b"a\xff.png\tb.png",
        b"a.png\tb\x00.png",
        b"a.png\tb.png\t" + LONG.encode(),
        b"a.png\t" + LONG.encode(),
        big,
        b"a.png\ta.png\ta.png",
        b"b.png\ta.png",
    ]
    with open("pairs.tsv", "wb") as f:
        f.write(b"\n".join(lines) + b"\n")
    r = _batch(weights, "pairs.tsv")
    assert r.exit_code == 1
    assert r.stderr.endswith('Error: 6 of 8 pairs failed (see their "error" fields)\n')
    assert r.stderr.count("\n") <= 2  # and at most the line on the answers' status before it
    assert len(r.stdout) < 20_000
    recs = [json.loads(line) for line in r.stdout.splitlines()]
    assert [rec["line"] for rec in recs] == list(range(1, 9))
    assert "homography" in recs[0] and "homography" in recs[7]
    assert recs[1]["error"] == "line is not valid UTF-8 (byte 0xff at byte 2)"
    assert recs[2]["error"] == "line holds a NUL byte"
    assert recs[3]["error"].startswith("cannot write '/tmp/000") and recs[3]["error"].endswith(": file name too long")
    assert recs[4]["error"].startswith("cannot read '/tmp/000") and recs[4]["error"].endswith(": file name too long")
    assert recs[5] == {"line": 6, "source": None, "target": None,
                       "error": f"line is {len(big)} bytes long, more than 16384: skipped"}
    assert recs[6]["error"] == "cannot write 'a.png': it is the input image 'a.png' (writing it would replace the image read)"


def test_batch_stdin_same_records_as_file(pair, weights):
    text = b"a.png\tb.png\nb\xfe.png\ta.png\n" + b"y" * 20000 + b"\nb.png\ta.png"  # no final newline
    with open("pairs.tsv", "wb") as f:
        f.write(text)
    from_file = _batch(weights, "pairs.tsv")
    from_stdin = _batch(weights, "-", input=text)
    assert from_file.exit_code == from_stdin.exit_code == 1
    strip = [{k: v for k, v in json.loads(line).items() if k != "elapsed_ms"} for line in from_file.stdout.splitlines()]
    strip2 = [{k: v for k, v in json.loads(line).items() if k != "elapsed_ms"} for line in from_stdin.stdout.splitlines()]
    assert strip == strip2 and [r["line"] for r in strip] == [1, 2, 3, 4]
    assert "error" in strip[1] and "error" in strip[2] and "homography" in strip[3]


def test_single_align_long_names_and_loops(pair, weights, tmp_path):
    r = ihn(["align", "a.png", LONG, "--weights", weights])
    assert r.exit_code == 3 and r.stderr.endswith(": file name too long\n") and r.stderr.count("\n") == 1
    r = ihn(["align", *pair, "--weights", weights, "-o", LONG])
    assert r.exit_code == 4 and r.stderr.endswith(": file name too long\n")
    os.symlink("loop1", "loop2")
    os.symlink("loop2", "loop1")
    r = ihn(["align", "a.png", "loop1", "--weights", weights])
    assert r.exit_code == 3
    assert r.stderr == "Error: cannot read 'loop1': too many levels of symbolic links (a symlink loop)\n"


def test_outputs_checked_before_any_is_written(pair, weights):
    # /proc refuses new files even to root: the overlay cannot be written, so -o must not be either.
    r = ihn(["align", *pair, "--weights", weights, "-o", "w.png", "--overlay", "/proc/overlay.png"])
    assert r.exit_code == 4 and r.stderr.startswith("Error: cannot write '/proc/overlay.png'")
    assert not os.path.exists("w.png")
    r = ihn(["align", *pair, "--weights", weights, "-o", "w.png", "--overlay", "./w.png"])
    assert r.exit_code == 4
    assert r.stderr == "Error: -o and --overlay name the same file './w.png' (give each output its own file)\n"
    before = open("a.png", "rb").read()
    r = ihn(["align", *pair, "--weights", weights, "-o", "a.png"])
    assert r.exit_code == 4 and "it is the input image 'a.png'" in r.stderr
    assert open("a.png", "rb").read() == before
    assert sorted(os.listdir(".")) == ["a.png", "b.png"]  # no output, no temporary file


def test_usage_errors_are_one_line():
    for args, text in ((["--bogus"], "Error: No such option '--bogus' (see 'main --help')\n"),
                       (["align", "--bogus"], "Error: No such option '--bogus' (see 'main align --help')\n"),
                       (["align"], "Error: give SRC and TGT (or --batch FILE) (see 'main align --help')\n")):
        r = ihn(args)
        assert r.exit_code == 2 and r.stderr == text, r.stderr


def test_ctrl_c_in_batch_exits_130_with_valid_ndjson(pair, weights, monkeypatch):
    from ihn_cli.cli import _batch

    real = _batch.chunk_records
    calls = []

    def interrupted_second_time(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(_batch, "chunk_records", interrupted_second_time)
    r = _batch_cli(weights, "a.png\tb.png\nb.png\ta.png\na.png\tb.png\n")
    assert r.exit_code == 130
    assert r.stderr == "Error: interrupted\n"
    recs = [json.loads(line) for line in r.stdout.splitlines()]
    assert [rec["line"] for rec in recs] == [1]


def test_a_chunk_is_bounded_by_its_pixels_as_well_as_its_pairs(pair, weights, monkeypatch):
    from ihn_cli.cli import _batch

    sizes = []
    real = _batch.chunk_records

    def count(aligner, chunk, *args):
        sizes.append(len(chunk))
        return real(aligner, chunk, *args)

    monkeypatch.setattr(_batch, "chunk_records", count)
    monkeypatch.setattr(_batch, "CHUNK_BYTES", 2 * 64 * 48 * 3 * 2)  # two pairs of 64x48 RGB
    text = "a.png\tb.png\n" * 5
    r = ihn(["align", "--weights", weights, "--iters", 2, "--refine", "none", "--passes", 1, "--batch", "-",
             "--batch-size", 16], input=text)
    assert r.exit_code == 0, r.stderr
    assert sizes == [2, 2, 1]
    assert [json.loads(x)["line"] for x in r.stdout.splitlines()] == [1, 2, 3, 4, 5]


def _batch_cli(weights, text):
    return ihn(["align", "--weights", weights, "--iters", 2, "--refine", "none", "--passes", 1,
                "--batch", "-", "--batch-size", 1], input=text)


def test_sigterm_during_a_write_leaves_no_temporary_file(tmp_path):
    script = textwrap.dedent("""
        import os, signal, sys, time
        from ihn_cli.cli._errors import error_edge
        from ihn_cli.atomic import atomic_write
        import click

        @click.command()
        @click.argument("path")
        def cmd(path):
            with error_edge():
                with atomic_write(path, "wb") as f:
                    f.write(b"half of it")
                    os.kill(os.getpid(), signal.SIGTERM)
                    time.sleep(10)

        cmd()
    """)
    out = tmp_path / "out.png"
    p = subprocess.run([sys.executable, "-c", script, str(out)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 143
    assert p.stderr == "Error: terminated (SIGTERM)\n"
    assert os.listdir(tmp_path) == []


@pytest.mark.slow
def test_batch_answers_a_slow_pipe_before_its_end(pair, weights):
    """A partial chunk is answered once the pipe has been quiet a moment: the first record comes
    back while the writer still holds the pipe open."""
    p = subprocess.Popen([sys.executable, "-m", "ihn_cli", "align", "--weights", weights, "--iters", "2",
                          "--refine", "none", "--passes", "1", "--batch", "-"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        p.stdin.write(b"a.png\tb.png\n")
        p.stdin.flush()
        # Without the idle flush nothing would come before stdin closes.
        ready, _, _ = select.select([p.stdout], [], [], 120)
        assert ready, "no record while the input pipe stays open"
        first = p.stdout.readline()
        assert json.loads(first)["line"] == 1
        p.stdin.write(b"b.png\ta.png\n")
        p.stdin.close()
        rest = p.stdout.read()
        assert [json.loads(x)["line"] for x in rest.splitlines()] == [2]
        assert p.wait(timeout=120) == 0
    finally:
        if p.poll() is None:
            p.kill()


@pytest.mark.slow
def test_real_sigint_in_batch_exits_130_after_whole_records(pair, weights):
    import signal

    # A shell without job control starts a background job with SIGINT ignored, and Python keeps an
    # inherited SIG_IGN (no KeyboardInterrupt): give the child the default, as a terminal would.
    p = subprocess.Popen([sys.executable, "-m", "ihn_cli", "align", "--weights", weights, "--iters", "2",
                          "--refine", "none", "--passes", "1", "--batch", "-"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        p.stdin.write(b"a.png\tb.png\n")
        p.stdin.flush()
        ready, _, _ = select.select([p.stdout], [], [], 120)
        assert ready
        first = p.stdout.readline()
        p.send_signal(signal.SIGINT)
        # stdin stays open until the process has ended: closing it first would race the signal
        # with the end of input, which ends the batch normally.
        p.wait(timeout=60)
        out, err = p.stdout.read(), p.stderr.read()
        p.stdin.close()
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130
    assert err == b"Error: interrupted\n"
    assert json.loads(first)["line"] == 1 and out == b""


@pytest.mark.slow
def test_large_image_is_aligned_at_working_resolution(pair, weights, monkeypatch):
    """A source bigger than --max-side reaches the aligner with that long side; the record's
    homography is in the full image's pixels (a 4x upscale of the same scene)."""
    from ihn_cli.api import Aligner

    MAX_SIDE = 1024

    big = cv2.resize(textured(0, 320, 240), (1600, 1200), interpolation=cv2.INTER_CUBIC)
    cv2.imwrite("big.jpg", big[:, :, ::-1])
    cv2.imwrite("small.png", cv2.resize(big, (400, 300), interpolation=cv2.INTER_AREA)[:, :, ::-1])
    seen = []
    real = Aligner.align

    def spy(self, src, tgt, **kw):
        res = real(self, src, tgt, **kw)
        seen.append((src.work.shape, tgt.work.shape, res.tgt_H_src.copy()))
        return res

    monkeypatch.setattr(Aligner, "align", spy)
    r = ihn(["align", "big.jpg", "small.png", "--weights", weights, "--iters", 2, "--passes", 1, "--max-side", 1024])
    assert r.exit_code == 0, r.stderr
    (src_shape, tgt_shape, H), = seen
    assert (src_shape, tgt_shape) == ((MAX_SIDE * 3 // 4, MAX_SIDE, 3), (300, 400, 3))
    rec = json.loads(r.stdout)
    assert rec["source_size"] == [1600, 1200] and rec["target_size"] == [400, 300]
    np.testing.assert_allclose(rec["homography"], H, rtol=1e-12, atol=1e-12)  # the library answers in full pixels
    # Written at full size: -o is at the target's size, warped from the full source.
    r = ihn(["align", "big.jpg", "small.png", "--weights", weights, "--iters", 2, "--passes", 1, "-o", "w.png"])
    assert r.exit_code == 0 and cv2.imread("w.png").shape == (300, 400, 3)


# ----------------------------------------------------------------------------------------------
# warp and matrices


def test_warp_matrix_edge_cases(pair, tmp_path):
    deep = "[" * 100000 + "]" * 100000
    r = ihn(["warp", "a.png", "--matrix", "-", "-o", "w.png"], input=deep)
    assert r.exit_code == 5
    assert r.stderr == "Error: matrix '<stdin>' is not a 3x3 matrix: its JSON is nested too deeply\n"
    (tmp_path / "deep.json").write_text(deep)
    from ihn_cli.errors import MatrixError
    from ihn_cli.homography_files import read_homography

    with pytest.raises(MatrixError, match="nested too deeply"):
        read_homography(tmp_path / "deep.json")
    # A scaled identity is the identity, however large the scale.
    r = ihn(["warp", "a.png", "--matrix", "-", "-o", "w.png"], input="[[1e300, 0, 0], [0, 1e300, 0], [0, 0, 1e300]]")
    assert r.exit_code == 0, r.stderr
    assert np.array_equal(cv2.imread("w.png"), cv2.imread("a.png"))
    r = ihn(["warp", "a.png", "--matrix", "-", "-o", "w.png"], input="[[1e300, 0, 0], [0, 1, 0], [0, 0, 1]]")
    assert r.exit_code == 5
    assert r.stderr == "Error: matrix '<stdin>': homography is singular or ill-conditioned (not invertible)\n"


def test_warp_size_out_of_range_is_usage_and_output_is_not_the_source(pair):
    ident = "[[1, 0, 0], [0, 1, 0], [0, 0, 1]]"
    r = ihn(["warp", "a.png", "--matrix", "-", "-o", "w.png", "--size", "100000x10"], input=ident)
    assert r.exit_code == 2
    assert r.stderr == ("Error: Invalid value for --size: invalid size '100000x10': each side must be at most 32767 "
                        "(see 'main warp --help')\n")
    before = open("a.png", "rb").read()
    r = ihn(["warp", "a.png", "--matrix", "-", "-o", "./a.png"], input=ident)
    assert r.exit_code == 4 and "it is the input image 'a.png'" in r.stderr
    assert open("a.png", "rb").read() == before
