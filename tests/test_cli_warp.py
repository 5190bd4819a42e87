"""``ihn warp``: matrix formats, output size rules, --inverse, stdin, the align | warp chain, errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from cli_support import H, W, ihn, make_pair, make_weights, read_rgb

# A mild perspective homography (tgt_H_src).
HOM = np.array([[1.05, 0.02, 3.0], [-0.01, 0.98, -2.0], [1e-4, -2e-4, 1.0]])


@pytest.fixture()
def here(tmp_path, monkeypatch):
    """Work in tmp_path with a.png / b.png there."""
    monkeypatch.chdir(tmp_path)
    make_pair(tmp_path)
    return tmp_path


def _expected(H_, size, path="a.png"):
    return cv2.warpPerspective(read_rgb(path), np.asarray(H_, np.float64), size, flags=cv2.INTER_LINEAR)


def _same(path, expected):
    got = read_rgb(path)
    assert got.shape == expected.shape
    assert np.abs(got.astype(int) - expected).max() <= 1


def test_bare_list_defaults_to_the_source_size(here):
    (here / "h.json").write_text(json.dumps(HOM.tolist()))
    r = ihn(["warp", "a.png", "--matrix", "h.json", "-o", "w.png"])
    assert r.exit_code == 0, r.stderr
    assert r.stdout == "" and r.stderr == ""
    _same("w.png", _expected(HOM, (W, H)))


@pytest.mark.parametrize("name", ["H.xml", "H.yml", "H.json"])
def test_opencv_filestorage_matrix(here, name):
    # What `ihn compare --gt` reads, `ihn warp --matrix` reads: a matrix written by cv2.FileStorage
    # (next to another node, at another scale: the warp does not depend on it).
    fs = cv2.FileStorage(str(here / name), cv2.FILE_STORAGE_WRITE)
    fs.write("note", "written by OpenCV")
    fs.write("H", HOM * 3.0)
    fs.release()
    r = ihn(["warp", "a.png", "--matrix", name, "-o", "w.png"])
    assert r.exit_code == 0, r.stderr
    _same("w.png", _expected(HOM, (W, H)))  # no sizes in the file: SRC's size
    r = ihn(["warp", "a.png", "--matrix", "-", "-o", "w2.png", "--size", "40x30"],
            input=(here / name).read_text())  # on stdin: the format from the content
    assert r.exit_code == 0, r.stderr
    _same("w2.png", _expected(HOM, (40, 30)))


def test_plain_text_matrix_oxford_and_hpatches(here):
    (here / "H1to2p").write_text("\n".join("  ".join(f"{v:.10e}" for v in row) for row in HOM) + "\n")
    (here / "H_1_2").write_text("# HPatches\n" + " ".join(repr(float(v)) for v in HOM.ravel()) + "\n")
    for path in ("H1to2p", "H_1_2"):
        r = ihn(["warp", "a.png", "--matrix", path, "-o", "w.png", "--like", "b.png"])
        assert r.exit_code == 0, r.stderr
        _same("w.png", _expected(HOM, (W, H)))
    (here / "short.txt").write_text("1 0 0 0 1 0 0 0")
    r = ihn(["warp", "a.png", "--matrix", "short.txt", "-o", "w.png"])
    assert (r.exit_code, r.stderr) == (5, "Error: matrix 'short.txt' must hold 9 numbers (a 3x3 matrix), "
                                          "found 8 values\n")
    fs = cv2.FileStorage(str(here / "two.xml"), cv2.FILE_STORAGE_WRITE)
    fs.write("A", np.eye(3))
    fs.write("B", HOM)
    fs.release()
    r = ihn(["warp", "a.png", "--matrix", "two.xml", "-o", "bad.png"])
    assert r.exit_code == 5 and "several 3x3 matrices (A, B); name the homography 'H'" in r.stderr
    assert not (here / "bad.png").exists()


def test_align_json_sizes_and_overrides(here):
    rec = {"homography": HOM.tolist(), "source_size": [W, H], "target_size": [40, 30]}
    (here / "r.json").write_text(json.dumps(rec, indent=2))
    r = ihn(["warp", "a.png", "--matrix", "r.json", "-o", "w.png"])
    assert r.exit_code == 0, r.stderr
    _same("w.png", _expected(HOM, (40, 30)))  # the JSON's target_size

    r = ihn(["warp", "a.png", "--matrix", "r.json", "-o", "w.png", "--size", "50x20"])
    assert r.exit_code == 0, r.stderr
    _same("w.png", _expected(HOM, (50, 20)))

    cv2.imwrite("like.png", np.zeros((25, 35, 3), np.uint8))
    r = ihn(["warp", "a.png", "--matrix", "r.json", "-o", "w.png", "--like", "like.png"])
    assert r.exit_code == 0, r.stderr
    _same("w.png", _expected(HOM, (35, 25)))

    # --inverse: the inverse matrix, and the JSON's source_size.
    r = ihn(["warp", "b.png", "--matrix", "r.json", "-o", "wi.png", "--inverse"])
    assert r.exit_code == 0, r.stderr
    _same("wi.png", _expected(np.linalg.inv(HOM), (W, H), "b.png"))


def test_ndjson_first_line_and_stdin(here):
    lines = [{"line": 1, "homography": HOM.tolist(), "target_size": [W, H]}, {"line": 2, "error": "x"}]
    text = "\n".join(json.dumps(x) for x in lines) + "\n"
    r = ihn(["warp", "a.png", "--matrix", "-", "-o", "w.png"], input=text)
    assert r.exit_code == 0, r.stderr
    _same("w.png", _expected(HOM, (W, H)))


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "matrix '<stdin>' is empty"),
        ("[[1, 0, 0], [0, 1", "matrix '<stdin>' is not JSON: Expecting ',' delimiter: line 1 column 18 (char 17)"),
        ('{"target_size": [4, 4]}', 'matrix \'<stdin>\' has no "homography" field'),
        ('{"line": 3, "error": "image not found"}', "matrix '<stdin>' is a failed alignment: image not found"),
        ("[[1, 0], [0, 1]]", "matrix '<stdin>': homography must be 3x3, got shape (2, 2)"),
        ('[["1", 0, 0], [0, 1, 0], [0, 0, 1]]', "matrix '<stdin>' is not a 3x3 list of numbers"),
        ("[[1, 0, 0], [0, 1, 0], [0, 0, NaN]]", "matrix '<stdin>': homography has non-finite entries (NaN or inf)"),
        ("[[1, 2, 3], [2, 4, 6], [0, 0, 1]]", "matrix '<stdin>': homography is singular or ill-conditioned (not invertible)"),
        ('{"homography": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "target_size": [0, 5]}',
         "matrix '<stdin>': target_size 0x5: width and height must be positive"),
        ('{"homography": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "target_size": [100000, 10]}',
         "matrix '<stdin>': target_size 100000x10: each side must be at most 32767"),
        ('{"homography": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "target_size": [30000, 30000]}',
         "matrix '<stdin>': target_size 30000x30000: 900000000 pixels, more than the limit of 100000000"),
        ('{"homography": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "target_size": [64, "48"]}',
         "matrix '<stdin>': target_size must be [width, height] in pixels"),
    ],
)  # fmt: skip
def test_bad_matrix_is_exit_5(here, text, message):
    r = ihn(["warp", "a.png", "--matrix", "-", "-o", "w.png"], input=text)
    assert r.exit_code == 5
    assert r.stderr == f"Error: {message}\n"
    assert not (here / "w.png").exists()


def test_other_errors(here):
    (here / "h.json").write_text(json.dumps(HOM.tolist()))
    r = ihn(["warp", "a.png", "--matrix", "nope.json", "-o", "w.png"])
    assert (r.exit_code, r.stderr) == (3, "Error: matrix file not found: 'nope.json'\n")
    r = ihn(["warp", "nope.png", "--matrix", "h.json", "-o", "w.png"])
    assert (r.exit_code, r.stderr) == (3, "Error: image not found: 'nope.png'\n")
    r = ihn(["warp", "a.png", "--matrix", "h.json", "-o", "w.gif"])
    assert r.exit_code == 4
    assert r.stderr.startswith("Error: cannot write 'w.gif': unknown image format (extension '.gif')")
    # Usage errors (exit 2): a bad --size, --size with --like, no -o, two stdins.
    for args in (["--size", "64x"], ["--size", "8x8", "--like", "b.png"], []):
        r = ihn(["warp", "a.png", "--matrix", "h.json", *(["-o", "w.png"] if args else []), *args])
        assert r.exit_code == 2, args
    assert "invalid size '64x': expected WxH, e.g. 640x480" in ihn(
        ["warp", "a.png", "--matrix", "h.json", "-o", "w.png", "--size", "64x"]
    ).stderr
    assert ihn(["warp", "-", "--matrix", "-", "-o", "w.png"]).exit_code == 2


def test_align_pipe_warp_chain(here, tmp_path_factory):
    weights = str(tmp_path_factory.mktemp("w") / "tiny.pt")
    make_weights(weights)
    r = ihn(["align", "a.png", "b.png", "--weights", weights, "--iters", 2, "-o", "direct.png"])
    assert r.exit_code == 0, r.stderr
    chained = ihn(["warp", "a.png", "--matrix", "-", "-o", "chained.png"], input=r.stdout)
    assert chained.exit_code == 0, chained.stderr
    # Same matrix, same size (the target's, from the JSON): the same pixels as align -o.
    assert np.array_equal(read_rgb("chained.png"), read_rgb("direct.png"))
