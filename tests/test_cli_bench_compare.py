"""``ihn bench`` and ``ihn compare`` end to end through the CLI, on tiny random-init weights."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from cli_support import ihn, make_weights

from ihn_cli.errors import ModelError
from ihn_cli.evaluate import random_texture
from ihn_cli.weights import registry_path

BENCH_FIELDS = {
    "model", "weights", "config", "engine", "engine_reason", "device", "precision", "precision_reason", "threads", "iters", "pairs", "warmup", "pair_size",
    "pairs_from", "seed", "latency_ms", "fps", "split_ms", "batched", "peak_memory", "baseline", "ratio",
}  # fmt: skip
METHOD_FIELDS = ["method", "label", "kind", "pipeline", "n", "mace", "median", "p90", "under_1px", "under_3px", "failures",
                 "ms_per_pair"]  # fmt: skip


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("weights") / "tiny-1s.pt"
    make_weights(path, "ihn-1s", name="tiny-1s")
    return str(path)


@pytest.fixture(scope="module")
def image_dir(tmp_path_factory):
    """Two 320x240 texture photos."""
    d = tmp_path_factory.mktemp("images")
    for i in range(2):
        cv2.imwrite(str(d / f"t{i}.png"), random_texture(240, 320, seed=i)[:, :, ::-1])
    return d


# --------------------------------------------------------------------------------------------
# bench


def test_bench_json_and_table(weights):
    r = ihn(["bench", "--weights", weights, "--pairs", 2, "--warmup", 1, "--batch-size", 2, "--threads", 1,
             "--device", "cpu", "--format", "json"])
    assert r.exit_code == 0, r.stderr
    rec = json.loads(r.stdout)
    assert set(rec) == BENCH_FIELDS
    assert rec["model"] == "tiny-1s" and rec["weights"] == weights and rec["config"]["image_size"] == 64
    assert rec["device"] == "cpu" and rec["precision"] == "fp32" and rec["threads"]["torch"] == 1
    assert rec["iters"] == 2 and rec["pairs"] == 2 and rec["warmup"] == 1 and rec["pair_size"] == [128, 128]
    lat = rec["latency_ms"]
    assert 0 < lat["min"] <= lat["median"] <= lat["p90"]
    assert rec["fps"] == pytest.approx(1000 / lat["mean"], rel=1e-3)
    assert set(rec["split_ms"]) == {"encoder", "corr", "iters", "other", "total"}
    assert rec["split_ms"]["encoder"] > 0 and rec["split_ms"]["corr"] > 0
    assert rec["batched"]["batch_size"] == 2 and rec["batched"]["pairs_per_s"] > 0
    assert rec["peak_memory"]["what"] == "process peak RSS" and rec["peak_memory"]["mib"] > 0
    assert rec["baseline"]["method"] == "sift" and rec["baseline"]["fps"] > 0
    assert rec["ratio"] == pytest.approx(rec["fps"] / rec["baseline"]["fps"], rel=1e-3)
    # The table is on stderr, the JSON alone on stdout.
    assert "SIFT+RANSAC" in r.stderr and "IHN fps / SIFT+RANSAC fps" in r.stderr and "peak memory" in r.stderr
    assert r.stdout.count("\n") == 1


def test_bench_random_init_says_so_and_skips_the_baseline():
    r = ihn(["bench", "--random-init", "--pairs", 1, "--warmup", 0, "--iters", 1, "--no-baseline", "--device", "cpu",
             "--format", "json"])
    assert r.exit_code == 0, r.stderr
    rec = json.loads(r.stdout)
    assert rec["weights"] == "random-init" and rec["model"] == "ihn-1s" and rec["iters"] == 1
    assert rec["baseline"] is None and rec["ratio"] is None and rec["batched"] is None
    assert "weights: random-init" in r.stderr


def test_bench_errors(weights, tmp_path):
    r = ihn(["bench", "--random-init", "--weights", weights])
    assert r.exit_code == 2 and "mutually exclusive" in r.stderr
    r = ihn(["bench", "--random-init", "--model", "ihn-9s"])
    assert r.exit_code == 6 and r.stderr.strip().startswith("Error: unknown model 'ihn-9s'")
    # A registered model without weights: the hint points at --random-init.
    shutil.copy(registry_path(), tmp_path / "registry.json")
    reg = json.loads((tmp_path / "registry.json").read_text())
    reg["models"]["ihn-1s"].update(file=None, sha256=None)
    (tmp_path / "registry.json").write_text(json.dumps(reg))
    r = ihn(["bench", "--model", "ihn-1s"], env={"IHN_WEIGHTS_DIR": str(tmp_path)})
    assert r.exit_code == 6
    assert r.stderr.count("\n") == 1 and "no trained weights for 'ihn-1s'" in r.stderr and "--random-init" in r.stderr


# --------------------------------------------------------------------------------------------
# compare


def test_compare_synthetic_json_and_plot(weights, image_dir, tmp_path):
    plot = tmp_path / "ace.png"
    r = ihn(["compare", image_dir, "--methods", f"ihn:{weights},sift,orb,magsac", "--pairs-per-image", 1,
             "--seed", 5, "--plot", plot, "--device", "cpu", "--format", "json"])
    assert r.exit_code == 0, r.stderr
    rec = json.loads(r.stdout)
    assert rec["pairs"] == 2 and rec["protocol"] == "synthetic" and rec["seed"] == 5 and rec["rho"] == 32.0
    assert rec["pairs_per_image"] == 1 and rec["images"] == 2 and rec["data"] == str(image_dir)
    assert rec["gt"] is None and rec["plot"] == str(plot) and rec["device"] == "cpu"
    methods = rec["methods"]
    assert [m["method"] for m in methods] == [f"ihn:{weights}", "sift", "orb", "magsac"]
    assert [m["label"] for m in methods] == ["tiny-1s", "SIFT+RANSAC", "ORB+RANSAC", "SIFT+MAGSAC++"]
    for m in methods:
        assert all(k in m for k in METHOD_FIELDS) and m["n"] == 2 and len(m["ace"]) == 2
        assert m["mace"] == pytest.approx(np.mean(m["ace"]), abs=1e-4)
        assert m["median"] == pytest.approx(np.median(m["ace"]), abs=1e-4)
        assert m["under_1px"] == np.mean(np.array(m["ace"]) < 1) and m["ms_per_pair"] > 0
    assert methods[0]["kind"] == "ihn" and methods[0]["iters"] == 2 and methods[0]["batch_size"] == 1
    assert methods[1]["mace"] < 1.0 and methods[1]["failures"] == 0  # SIFT on clean textured pairs
    # The plot is a PNG of the documented size.
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = cv2.imread(str(plot))
    assert img is not None and img.shape == (800, 1200, 3)
    # The table on stderr.
    assert "MACE" in r.stderr and "SIFT+MAGSAC++" in r.stderr and "2 synthetic pairs" in r.stderr
    assert "tiny-1s: 1 pass" in r.stderr and [m["pipeline"] for m in methods] == ["1 pass"] + [None] * 3


def _fits(text: str, columns: int) -> None:
    """No line wider than the terminal, no cell cut short."""
    widest = max(text.splitlines(), key=len)
    assert len(widest) <= columns, widest
    assert "\u2026" not in text  # rich's ellipsis: a cut cell


@pytest.mark.parametrize("columns", [80, 200])
def test_compare_table_fits_the_terminal(weights, image_dir, columns):
    r = ihn(["compare", image_dir, "--methods", f"ihn:{weights}+p2+ecc,sift,orb,magsac", "--pairs-per-image", 1,
             "--device", "cpu", "--format", "json"], env={"COLUMNS": str(columns)})
    assert r.exit_code == 0, r.stderr
    _fits(r.stderr, columns)
    methods = json.loads(r.stdout)["methods"]
    for m in methods:  # every figure whole
        for figure in (m["label"], f"{m['mace']:.2f}", f"{m['p90']:.2f}", f"{100 * m['under_3px']:.1f}%",
                       f"{m['failures']}/{m['n']}", f"{m['ms_per_pair']:.2f}"):
            assert figure in r.stderr, figure
    header = [line for line in r.stderr.splitlines() if "MACE" in line]
    assert len(header) == 1 and "ms/pair" in header[0]
    row = next(line for line in r.stderr.splitlines() if line.lstrip().startswith("tiny-1s+p2+ecc"))
    if columns == 200:  # one table, the pipeline in its column
        assert "pipeline" in header[0] and "2 passes + ecc" in row
    else:  # the pipeline as a note below the table
        assert "pipeline" not in header[0] and "tiny-1s+p2+ecc: 2 passes + ecc" in r.stderr


def test_tables_fall_back_to_one_block_per_row_when_narrow(monkeypatch, capsys):
    from ihn_cli.cli.compare import _table

    long_name = "ihn:runs/an-experiment-with-a-long-name/ihn-2s.pt+features+p3+fullres"
    results = [{"label": long_name, "pipeline": "features start + 3 passes + fullres", "mace": 123.456, "median": 0.5,
                "p90": 1.25, "under_1px": 0.5, "under_3px": 1.0, "failures": 12, "n": 1000, "ms_per_pair": 12345.678},
               {"label": "SIFT+RANSAC", "pipeline": None, "mace": 0.25, "median": 0.2, "p90": 0.5, "under_1px": 1.0,
                "under_3px": 1.0, "failures": 0, "n": 1000, "ms_per_pair": 40.0}]  # fmt: skip
    for columns in (200, 80, 40):
        monkeypatch.setenv("COLUMNS", str(columns))
        _table(results, "1000 synthetic pairs")
        err = capsys.readouterr().err
        _fits(err, columns)
        for figure in ("123.46", "0.50", "1.25", "50.0%", "12/1000", "12345.68", "SIFT+RANSAC"):
            assert figure in err, (columns, figure)
        assert (long_name in err) == (columns >= 80)  # in its row or its note; folded in its block
        assert ("\n  MACE " in err) == (columns == 40)  # the narrow layout: one "name  value" line per figure


def test_bench_tables_fit_80_columns(weights):
    r = ihn(["bench", "--weights", weights, "--pairs", 1, "--warmup", 0, "--device", "cpu"], env={"COLUMNS": "80"})
    assert r.exit_code == 0, r.stderr
    _fits(r.stderr, 80)
    assert "median ms" in r.stderr and "corr volume" in r.stderr


@pytest.mark.slow
def test_compare_moving_objects_and_pass_suffix(weights, image_dir):
    r = ihn(["compare", image_dir, "--methods", f"ihn:{weights}+p2,sift", "--pairs-per-image", 1, "--seed", 5,
             "--moving-objects", "--device", "cpu", "--format", "json"])
    assert r.exit_code == 0, r.stderr
    rec = json.loads(r.stdout)
    assert rec["moving_objects"] is True and rec["pairs"] == 2
    assert [m["label"] for m in rec["methods"]] == ["tiny-1s+p2", "SIFT+RANSAC"]
    plain = json.loads(ihn(["compare", image_dir, "--methods", "sift", "--pairs-per-image", 1, "--seed", 5,
                            "--format", "json"]).stdout)
    assert plain["moving_objects"] is False
    assert plain["methods"][0]["ace"] != rec["methods"][1]["ace"]  # SIFT saw different sources


@pytest.mark.slow
def test_compare_gt_list_full_resolution(weights, tmp_path):
    # A 320x240 pair with a known perspective change, cut from a larger texture; H as OpenCV XML.
    big = random_texture(400, 480, seed=9)
    w, h, x0, y0 = 320, 240, 80, 80
    src_c = np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
    H = cv2.getPerspectiveTransform(src_c, src_c + np.float32([[-12, 8], [10, -6], [14, 12], [-8, -10]]))
    T = np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]], np.float64)
    src = cv2.warpPerspective(big, T @ H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    tgt = big[y0 : y0 + h, x0 : x0 + w]
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "1.png"), src[:, :, ::-1])
    cv2.imwrite(str(tmp_path / "img" / "2.png"), tgt[:, :, ::-1])
    fs = cv2.FileStorage(str(tmp_path / "H1to2.xml"), cv2.FILE_STORAGE_WRITE)
    fs.write("H", H)
    fs.release()
    (tmp_path / "pairs.tsv").write_text("img/1.png\timg/2.png\tH1to2.xml\n")

    r = ihn(["compare", "--gt", tmp_path / "pairs.tsv", "--methods", f"sift,ihn:{weights}", "--device", "cpu",
             "--format", "json"])
    assert r.exit_code == 0, r.stderr
    rec = json.loads(r.stdout)
    assert rec["pairs"] == 1 and rec["protocol"] == "ground truth" and rec["data"] is None
    sift, tiny = rec["methods"]
    assert sift["ace"][0] < 1.0  # in full-size target pixels
    assert tiny["n"] == 1 and np.isfinite(tiny["ace"][0])
    assert "1 real pair from" in r.stderr


def test_compare_errors(weights, image_dir, tmp_path):
    r = ihn(["compare", image_dir, "--methods", "sift,foo"])
    assert r.exit_code == 6
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("Error: unknown method 'foo'")
    r = ihn(["compare", image_dir, "--methods", "ihn:" + str(tmp_path / "none.pt")])
    assert r.exit_code == 7 and "not found" in r.stderr
    r = ihn(["compare", image_dir, "--gt", tmp_path / "x.tsv"])
    assert r.exit_code == 2 and "not both" in r.stderr
    r = ihn(["compare"])
    assert r.exit_code == 2
    r = ihn(["compare", image_dir, "--methods", "sift", "--plot", tmp_path / "ace.xyz"])
    assert r.exit_code == 4 and "unknown image format" in r.stderr
    r = ihn(["compare", tmp_path / "no-such-dir", "--methods", "sift"])
    assert r.exit_code == 3 and "not a directory" in r.stderr


def test_compare_method_suffixes(weights, image_dir):
    from ihn_cli.evaluate import resolve_method
    from ihn_cli.pipeline import DEFAULT, NETWORK, Pipeline

    m = resolve_method(f"ihn:{weights}+ecc", device="cpu")
    assert m.pipeline == Pipeline(passes=1, refine="ecc", confidence="none") and m.label == "tiny-1s+ecc"
    assert m.aligner is not None and m.options == m.pipeline.as_dict()
    assert resolve_method(f"ihn:{weights}+features+ecc", device="cpu").pipeline == Pipeline(
        init="features", passes=1, refine="ecc", confidence="none")
    # A bare name is the network alone; +default is what `ihn align` runs, without the confidence.
    assert resolve_method(f"ihn:{weights}", device="cpu").pipeline == NETWORK
    assert resolve_method(f"ihn:{weights}+default", device="cpu").pipeline == DEFAULT.with_(confidence="none")
    assert resolve_method(f"ihn:{weights}+default+p1", device="cpu").pipeline.describe() == "1 pass + best"
    with pytest.raises(ModelError, match="apply to IHN methods only"):
        resolve_method("sift+ecc")
    r = ihn(["compare", image_dir, "--methods", f"ihn:{weights},ihn:{weights}+ecc", "--pairs-per-image", 1,
             "--device", "cpu", "--format", "json"])
    assert r.exit_code == 0, r.stderr
    coarse, refined = json.loads(r.stdout)["methods"]
    assert refined["label"] == "tiny-1s+ecc" and refined["n"] == coarse["n"] == 2
    assert (coarse["pipeline"], refined["pipeline"]) == ("1 pass", "1 pass + ecc")
