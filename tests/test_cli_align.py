"""``ihn align``: the JSON record, the images it writes, stdin, batches and its error lines."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from cli_support import CORNERS, H, W, ihn, make_pair, make_weights, read_rgb, status_line, textured

FIELDS = [
    "source", "target", "source_size", "target_size", "homography", "inverse", "corners",
    "model", "iters", "scales", "elapsed_ms", "device", "precision", "precision_reason", "engine", "init", "passes",
    "refined", "refine_status", "refine_start", "refine_detail", "refine_stats", "confidence", "status", "outputs",
]  # fmt: skip


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """Random-init tiny weights: {"1s": path, "2s": path, "mov": path}."""
    d = tmp_path_factory.mktemp("weights")
    out = {}
    for key, preset in (("1s", "ihn-1s"), ("2s", "ihn-2s"), ("mov", "ihn-mov-1s")):
        out[key] = str(d / f"tiny-{key}.pt")
        make_weights(out[key], preset, name=f"tiny-{key}")
    return out


@pytest.fixture()
def pair(tmp_path, monkeypatch):
    """Work in tmp_path, with a.png / b.png there; returns the relative names."""
    monkeypatch.chdir(tmp_path)
    make_pair(tmp_path)
    return "a.png", "b.png"


def _align(args, weights, key="1s", **kw):
    return ihn(["align", *args, "--weights", weights[key], "--iters", 2], **kw)


def test_json_record_fields_types_and_geometry(pair, weights):
    from ihn_cli.cli._outputs import status_warning

    r = _align(pair, weights)
    assert r.exit_code == 0, r.stderr
    assert r.stdout.count("\n") == 1  # exactly one JSON object, one line
    rec = json.loads(r.stdout)
    warning = status_warning(rec)  # random-init weights: the answer may well be doubtful
    assert r.stderr == ("" if warning is None else warning + "\n")
    assert list(rec) == FIELDS
    assert rec["source"] == "a.png" and rec["target"] == "b.png"
    assert rec["source_size"] == [W, H] and rec["target_size"] == [W, H]
    assert rec["model"] == "tiny-1s" and rec["iters"] == 2 and rec["scales"] == 1
    assert rec["device"] == "cpu" and rec["precision"] == "fp32"
    assert isinstance(rec["elapsed_ms"], float) and rec["elapsed_ms"] > 0
    assert rec["outputs"] == {"warped": None, "overlay": None, "mask": None}

    Hm = np.array(rec["homography"])
    inv = np.array(rec["inverse"])
    assert Hm.shape == inv.shape == (3, 3)
    assert all(isinstance(v, float) for row in rec["homography"] + rec["inverse"] for v in row)
    assert Hm[2, 2] == 1.0 and inv[2, 2] == 1.0
    prod = Hm @ inv
    np.testing.assert_allclose(prod / prod[2, 2], np.eye(3), atol=1e-12)
    # corners: the source's TL, TR, BR, BL pixel centres through H, as OpenCV computes it.
    np.testing.assert_allclose(rec["corners"], cv2.perspectiveTransform(CORNERS, Hm)[0], rtol=0, atol=1e-9)


@pytest.mark.slow
def test_outputs_warped_overlay_and_mask(pair, weights):
    r = _align([*pair, "-o", "w.png", "--overlay", "o.jpg"], weights)
    assert r.exit_code == 0, r.stderr
    rec = json.loads(r.stdout)
    assert rec["outputs"] == {"warped": "w.png", "overlay": "o.jpg", "mask": None}
    warped = read_rgb("w.png")
    # The source seen in the target's frame, at the target's size, as OpenCV warps it.
    expected = cv2.warpPerspective(read_rgb("a.png"), np.array(rec["homography"]), (W, H), flags=cv2.INTER_LINEAR)
    assert warped.shape == (H, W, 3)
    assert np.abs(warped.astype(int) - expected).max() <= 1
    assert read_rgb("o.jpg").shape == (H, W, 3)

    r = _align([*pair, "--mask", "m.png"], weights, key="mov")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["outputs"]["mask"] == "m.png"
    mask = read_rgb("m.png")
    assert mask.shape == (H, W) and mask.dtype == np.uint8  # gray, in the source's frame


@pytest.mark.slow
def test_overlay_styles_are_the_library_pictures(pair, weights):
    from ihn_cli.render import render_overlay

    for style in ("falsecolor", "checker", "blend"):
        args = [*pair, "--overlay", f"o-{style}.png"] + (["--overlay-style", style] if style != "falsecolor" else [])
        r = _align(args, weights)
        assert r.exit_code == 0, r.stderr
        H_rec = np.array(json.loads(r.stdout)["homography"])
        expected = render_overlay(read_rgb("a.png"), read_rgb("b.png"), H_rec, style=style)
        np.testing.assert_array_equal(read_rgb(f"o-{style}.png"), expected)  # falsecolor is the default

    r = _align([*pair, "--overlay-style", "checker"], weights)
    assert r.exit_code == 2
    assert r.stderr == "Error: --overlay-style needs --overlay FILE (see 'main align --help')\n"
    assert r.stdout == ""


def test_mask_needs_a_mov_model(pair, weights):
    r = _align([*pair, "--mask", "m.png"], weights)
    assert r.exit_code == 6
    assert r.stderr == (
        "Error: --mask needs a model with an inlier mask; 'tiny-1s' has none (use a -mov model, e.g. --model ihn-mov-2s)\n"
    )
    assert r.stdout == ""


def test_bad_output_extension_fails_before_any_work(pair):
    # The weights file does not exist: had the model been loaded first, this would be exit 7.
    r = ihn(["align", *pair, "-o", "x.xyz", "--weights", "missing.pt"])
    assert r.exit_code == 4
    assert r.stderr == (
        "Error: cannot write 'x.xyz': unknown image format (extension '.xyz'); "
        "supported: .png, .jpg, .jpeg, .tif, .tiff, .webp, .bmp\n"
    )
    r = ihn(["align", *pair, "--overlay", "nodir/o.png", "--weights", "missing.pt"])
    assert r.exit_code == 4
    assert r.stderr == "Error: cannot write 'nodir/o.png': directory 'nodir' does not exist\n"


@pytest.mark.parametrize(
    "args, code, line",
    [
        (["a.png", "nope.png"], 3, "image not found: 'nope.png'"),
        # The images are read while the model loads: a bad image is still the error reported.
        (["nope.png", "b.png", "--weights", "missing.pt"], 3, "image not found: 'nope.png'"),
        (["a.png", "b.png", "--weights", "missing.pt"], 7, "weights file 'missing.pt' not found"),
        (
            ["a.png", "b.png", "--weights", "junk.pt"],
            7,
            "weights file 'junk.pt' is corrupt or not an ihn-cli weights file",
        ),
    ],
)
def test_error_lines_and_exit_codes(pair, weights, args, code, line):
    with open(weights["1s"], "rb") as f, open("junk.pt", "wb") as g:
        g.write(f.read()[:1000])  # a truncated weights file
    if "--weights" not in args:
        args = [*args, "--weights", weights["1s"]]
    r = ihn(["align", *args])
    assert r.exit_code == code
    assert r.stderr == f"Error: {line}\n"
    assert r.stdout == ""


@pytest.mark.slow
def test_scales_and_iters(pair, weights):
    r = _align([*pair, "--scales", "1"], weights, key="2s")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["scales"] == 1
    r = _align(pair, weights, key="2s")
    assert json.loads(r.stdout)["scales"] == 2
    r = _align([*pair, "--scales", "2"], weights)  # a 1-scale model
    assert r.exit_code == 3
    assert r.stderr == "Error: scales must be between 1 and 1 for model 'tiny-1s'\n"
    r = ihn(["align", *pair, "--iters", "0"])
    assert r.exit_code == 2  # click's own usage error


@pytest.mark.slow
def test_stdin_source_gives_the_same_answer(pair, weights):
    by_path = json.loads(_align(pair, weights).stdout)
    with open("a.png", "rb") as f:
        r = _align(["-", "b.png"], weights, input=f.read())
    assert r.exit_code == 0, r.stderr
    rec = json.loads(r.stdout)
    assert rec["source"] == "-"
    assert rec["homography"] == by_path["homography"]

    r = ihn(["align", "-", "-"])
    assert r.exit_code == 2
    assert "SRC and TGT cannot both be '-' (stdin)" in r.stderr


@pytest.mark.slow
def test_text_format(pair, weights):
    r = _align([*pair, "--format", "text", "-o", "w.png"], weights)
    assert r.exit_code == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == f"source      a.png  ({W}x{H})"
    assert lines[1] == f"target      b.png  ({W}x{H})"
    assert lines[-1] == "wrote warped  w.png"
    assert any(line.startswith("  TL (   0,    0) -> (") for line in lines)


def test_usage_errors(pair):
    for args in (["a.png"], ["a.png", "b.png", "--batch", "x.tsv"], ["--batch", "x.tsv", "-o", "w.png"]):
        r = ihn(["align", *args])
        assert r.exit_code == 2, args
    r = ihn(["align", *pair, "--model", "ihn-1s", "--weights", "w.pt"])
    assert r.exit_code == 2
    assert "--model and --weights are mutually exclusive" in r.stderr


# ----------------------------------------------------------------------------------------------
# batch


@pytest.mark.slow
def test_batch_bad_line_in_the_middle(pair, weights):
    with open("pairs.tsv", "w") as f:
        f.write("a.png\tb.png\tw1.png\n# a comment\n\nb.png\tnope.png\nb.png\ta.png\n")
    r = ihn(["align", "--batch", "pairs.tsv", "--weights", weights["1s"], "--iters", 2])
    assert r.exit_code == 1
    assert r.stderr == status_line(r.stdout) + 'Error: 1 of 3 pairs failed (see their "error" fields)\n'
    recs = [json.loads(line) for line in r.stdout.splitlines()]
    assert [rec["line"] for rec in recs] == [1, 4, 5]  # the file's own line numbers
    assert recs[1] == {"line": 4, "source": "b.png", "target": "nope.png", "error": "image not found: 'nope.png'"}
    assert list(recs[0]) == ["line", *FIELDS] and list(recs[2]) == ["line", *FIELDS]
    assert recs[0]["outputs"] == {"warped": "w1.png", "overlay": None, "mask": None}
    assert read_rgb("w1.png").shape == (H, W, 3)
    assert (recs[2]["source"], recs[2]["target"]) == ("b.png", "a.png")
    # The same answers as one pair at a time.
    for rec, args in ((recs[0], pair), (recs[2], pair[::-1])):
        single = json.loads(_align(args, weights).stdout)
        np.testing.assert_allclose(rec["homography"], single["homography"], atol=1e-6)


@pytest.mark.slow
def test_batch_from_stdin_chunks_and_line_errors(pair, weights):
    text = "".join(
        [
            "a.png\tb.png\n",
            "just-one-column\n",
            "a.png\tb.png\tw.xyz\n",
            "a.png\t-\n",
            "b.png\ta.png\tnodir/w.png\n",
            "b.png\ta.png\n",
        ]
    )
    runs = [
        ihn(["align", "--batch", "-", "--weights", weights["1s"], "--iters", 2, "--batch-size", n], input=text)
        for n in (1, 16)
    ]
    for r in runs:
        assert r.exit_code == 1
        assert r.stderr == status_line(r.stdout) + 'Error: 4 of 6 pairs failed (see their "error" fields)\n'
    recs = [[json.loads(line) for line in r.stdout.splitlines()] for r in runs]
    assert [rec["line"] for rec in recs[0]] == [1, 2, 3, 4, 5, 6]
    errors = [rec.get("error") for rec in recs[0]]
    assert errors == [
        None,
        "expected SOURCE<TAB>TARGET[<TAB>OUTPUT], got 1 column(s)",
        "cannot write 'w.xyz': unknown image format (extension '.xyz'); supported: .png, .jpg, .jpeg, .tif, .tiff, .webp, .bmp",
        "'-' (stdin or stdout) cannot be used inside a batch file",
        "cannot write 'nodir/w.png': directory 'nodir' does not exist",
        None,
    ]
    assert recs[0][1]["target"] is None
    # Chunk size does not change the answers.
    for a, b in zip(*recs):
        if "error" in a:
            assert a == b
        else:
            np.testing.assert_allclose(a["homography"], b["homography"], atol=1e-6)


@pytest.mark.slow
def test_batch_all_good_exits_0_and_missing_batch_file(pair, weights):
    with open("pairs.tsv", "w") as f:
        f.write("a.png\tb.png\n")
    r = ihn(["align", "--batch", "pairs.tsv", "--weights", weights["1s"], "--iters", 2])
    assert r.exit_code == 0, r.stderr
    assert r.stderr == status_line(r.stdout)
    assert json.loads(r.stdout)["line"] == 1

    r = ihn(["align", "--batch", "nope.tsv", "--weights", weights["1s"]])
    assert r.exit_code == 3
    assert r.stderr == "Error: batch file not found: 'nope.tsv'\n"



def test_estimate_defaults(pair, weights):
    rec = json.loads(_align(pair, weights).stdout)
    assert rec["init"] == {"mode": "identity", "used": "identity", "inliers": None, "motion_px": None}
    assert rec["refine_status"] in ("ok", "failed", "diverged", "worse")  # ECC ran (random network: any verdict)
    assert rec["confidence"]["mode"] == "fast" and rec["confidence"]["fb_error_px"] is None
    assert rec["passes"] in (1, 2)  # 2 asked; a second pass that lowers the NCC is not kept


def test_passes_option(pair, weights):
    rec = json.loads(_align([*pair, "--passes", "1", "--refine", "none"], weights).stdout)
    assert rec["passes"] == 1
    r = _align([*pair, "--passes", "9"], weights)
    assert r.exit_code == 2 and "--passes" in r.stderr


@pytest.mark.slow
def test_large_images_are_aligned_on_copies_of_max_side(tmp_path, monkeypatch, weights):
    # 2300 px wide: the CLI and the library align copies with a long side of --max-side (default
    # 2048) and answer in the full images' pixels; --batch alike.
    from ihn_cli.api import Aligner

    monkeypatch.chdir(tmp_path)
    src = textured(5, w=2300, h=1000)
    cv2.imwrite("a.png", src[:, :, ::-1])
    cv2.imwrite("b.png", np.roll(src, 3, axis=1)[:, :, ::-1])
    aligner = Aligner.from_file(weights["1s"])
    a, b = read_rgb("a.png"), read_rgb("b.png")
    seen = set()
    for side, args in ((2048, []), (1024, ["--max-side", "1024"]), (2300, ["--max-side", "4096"])):
        r = _align(["a.png", "b.png", *args], weights)
        assert r.exit_code == 0, r.stderr
        rec = json.loads(r.stdout)
        expected = aligner.align(a, b, iters=2, max_side=side)  # arrays: reduced as the files are
        np.testing.assert_allclose(rec["homography"], expected.tgt_H_src, rtol=1e-12, atol=1e-9)
        assert rec["source_size"] == [2300, 1000] and rec["refine_status"] == expected.refine_status
        batch = _align(["--batch", "-", *args], weights, input="a.png\tb.png\n")
        assert json.loads(batch.stdout)["homography"] == rec["homography"]
        seen.add(json.dumps(rec["homography"]))
    assert len(seen) == 3  # the working size changes the answer a little: each side was used
    assert _align(["a.png", "b.png", "--max-side", "100"], weights).exit_code == 2


@pytest.mark.slow
def test_a_large_photo_gets_the_same_answer_from_the_library_and_every_output(tmp_path, monkeypatch, weights):
    """A real photo larger than --max-side: `ihn align`, with -o, with --overlay, in a batch with an
    OUTPUT column, and `Aligner.align` on the same files give one record (in the full images'
    pixels), and -o is the full source warped by that homography."""
    from pathlib import Path

    from ihn_cli.api import Aligner
    from ihn_cli.render import warp_image
    from ihn_cli.result import pair_record

    examples = Path(__file__).resolve().parents[1] / "examples"
    monkeypatch.chdir(tmp_path)
    big = cv2.resize(cv2.imread(str(examples / "coffee_src.jpg")), (3200, 2400), interpolation=cv2.INTER_CUBIC)
    cv2.imwrite("big.jpg", big)
    cv2.imwrite("tgt.png", cv2.imread(str(examples / "coffee_tgt.jpg")))
    lib = Aligner.from_file(weights["1s"]).align("big.jpg", "tgt.png", iters=2)
    expected = pair_record("big.jpg", "tgt.png", lib, {"warped": None, "overlay": None, "mask": None})
    assert expected["source_size"] == [3200, 2400]

    def record(args, **kw):
        r = _align(args, weights, **kw)
        assert r.exit_code == 0, r.stderr
        return json.loads(r.stdout)

    answers = {
        "plain": record(["big.jpg", "tgt.png"]),
        "-o": record(["big.jpg", "tgt.png", "-o", "w.png"]),
        "--overlay": record(["big.jpg", "tgt.png", "--overlay", "o.png"]),
        "--batch": record(["--batch", "-"], input="big.jpg\ttgt.png\tbw.png\n"),
    }
    for how, rec in answers.items():
        for key in ("source_size", "target_size", "homography", "corners", "refine_status", "confidence"):
            assert rec[key] == expected[key], (how, key)
    warped = warp_image(read_rgb("big.jpg"), lib.tgt_H_src, tuple(lib.tgt_wh))
    for out in ("w.png", "bw.png"):
        np.testing.assert_array_equal(read_rgb(out), warped)
    assert read_rgb("o.png").shape[:2] == read_rgb("tgt.png").shape[:2]


def test_an_answer_that_is_not_ok_says_so_on_stderr_and_exits_0(tmp_path, monkeypatch, weights):
    """Two unrelated images: the record's status is failed, one warning line on stderr, exit 0;
    in a batch, one summary line at the end."""
    monkeypatch.chdir(tmp_path)
    cv2.imwrite("x.png", textured(11)[:, :, ::-1])
    cv2.imwrite("y.png", textured(12)[:, :, ::-1])
    r = _align(["x.png", "y.png"], weights)
    rec = json.loads(r.stdout)
    assert r.exit_code == 0 and rec["status"] == "failed" and rec["confidence"]["score"] < 0.02
    assert r.stderr == (f"Warning: the answer has likely failed (confidence {rec['confidence']['score']:.3f}): "
                        "the images may not show the same scene, or overlap too little\n")
    r = _align(["--batch", "-"], weights, input="x.png\ty.png\ny.png\tx.png\n")
    assert r.exit_code == 0 and [json.loads(x)["status"] for x in r.stdout.splitlines()] == ["failed"] * 2
    assert r.stderr == 'Warning: 2 failed answers of 2 (see their "status")\n'
    assert _align(["x.png", "y.png", "--min-confidence", "0.5"], weights).exit_code == 9


def test_status_follows_the_score():
    from ihn_cli.cli._outputs import status_summary, status_warning
    from ihn_cli.confidence import FAILED_SCORE, OK_SCORE, status

    assert [status(s) for s in (None, 0.0, FAILED_SCORE, OK_SCORE - 1e-9, OK_SCORE, 1.0)] == [
        None, "failed", "doubtful", "doubtful", "ok", "ok"]
    assert status_warning({"status": "ok"}) is None and status_warning({"status": None}) is None
    assert status_warning({"status": "doubtful", "confidence": {"score": 0.1234}}) == (
        "Warning: doubtful answer (confidence 0.123, ok from 0.32); --min-confidence rejects such answers")
    assert status_summary({"ok": 5}, 5, "answers") is None
    assert status_summary({"ok": 5, "doubtful": 2, "failed": 1}, 8, "answers") == (
        'Warning: 2 doubtful and 1 failed answers of 8 (see their "status")')


def test_threads_option_reaches_the_engine_and_opencv(pair, weights, monkeypatch):
    import cv2 as cv

    from ihn_cli.cli import _options

    seen = {}
    real = _options.load_aligner

    def spy(*args, **kw):
        seen["threads"] = kw.get("threads")
        return real(*args, **kw)

    monkeypatch.setattr("ihn_cli.cli.align.load_aligner", spy)
    before = cv.getNumThreads()
    try:
        r = _align([*pair, "--threads", "1"], weights)
        assert r.exit_code == 0, r.stderr
        assert seen["threads"] == 1 and cv.getNumThreads() == 1
    finally:
        cv.setNumThreads(before)
    assert _align([*pair, "--threads", "-1"], weights).exit_code == 2
