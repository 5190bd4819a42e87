"""``ihn stitch``: the overlap graph, the global adjustment, the mosaic, and the CLI's bad inputs."""

from __future__ import annotations

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from cli_support import ihn, val_photo

from ihn_cli import geometry as geo
from ihn_cli.evaluate.mosaic_bench import make_tile_set, mosaic_error
from ihn_cli.stitch import adjust as adj
from ihn_cli.stitch import plan, render


def scene(w: int = 720, h: int = 480, seed: int = 0) -> np.ndarray:
    """A ``(h, w, 3)`` uint8 picture with texture at several scales and shapes (SIFT finds plenty)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for sigma, amp in ((12, 0.5), (4, 0.3), (1.2, 0.2)):
        img += amp * cv2.GaussianBlur(rng.random((h, w, 3), dtype=np.float32), (0, 0), sigma)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    for _ in range(60):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(4, 25)), c, -1)
        else:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(5, 40)), y + int(rng.integers(5, 40))), c, -1)
    return img


class TruthAligner:
    """Answers every pair with its true homography; ``corrupt``: pairs ``(i, j)`` whose answer is
    moved by 25 px. The images it is given are parts of the tiles (the plan aligns the boxes of
    each overlap): each is found in its tile, and the answer is between the parts' pixels."""

    name = "truth"

    def __init__(self, tiles, photo_H_tile, corrupt=()):
        self.tiles = tiles
        self.truth, self.corrupt, self.calls = photo_H_tile, set(corrupt), []

    def locate(self, part):
        """``(tile index, tile_H_part)``: the tile ``part`` was cut from, and the offset."""
        for k, t in enumerate(self.tiles):
            if t.shape[0] < part.shape[0] or t.shape[1] < part.shape[1]:
                continue
            d = cv2.matchTemplate(t, np.ascontiguousarray(part), cv2.TM_SQDIFF)
            y, x = np.unravel_index(int(np.argmin(d)), d.shape)
            if np.array_equal(t[y:y + part.shape[0], x:x + part.shape[1]], part):
                return k, np.array([[1, 0, x], [0, 1, y], [0, 0, 1]], np.float64)
        raise AssertionError("an image that is no part of a tile")

    def align(self, a, b, init=None):
        (i, tile_H_a), (j, tile_H_b) = self.locate(a), self.locate(b)
        self.calls.append((i, j))
        H = geo.compose(geo.invert(self.truth[j]), self.truth[i])
        if (i, j) in self.corrupt:
            H = geo.compose(np.array([[1, 0, 25.0], [0, 1, 0], [0, 0, 1]]), H)
        H = geo.compose(geo.invert(tile_H_b), geo.compose(H, tile_H_a))
        return SimpleNamespace(tgt_H_src=H, confidence=SimpleNamespace(score=0.9), refine_status="ok")


def _corner_errors(m, ts) -> np.ndarray:
    """Each tile's largest corner error, px of the photo, with the mosaic frame mapped onto the photo
    through the reference tile's truth (no fit: the mosaic keeps the reference's pixels)."""
    ref = m.reference
    photo_H_mosaic = geo.compose(ts.photo_H_tile[ref], geo.invert(m.images[ref].mosaic_H))
    out = []
    for r, H_true, t in zip(m.images, ts.photo_H_tile, ts.tiles):
        c = geo.image_corners(t.shape[0], t.shape[1])
        est = geo.project(geo.compose(photo_H_mosaic, r.mosaic_H), c)
        out.append(np.abs(est - geo.project(H_true, c)).max())
    return np.array(out)


def _grid_edges(truth, whs, pairs, corrupt=None):
    edges = []
    for i, j in pairs:
        H = geo.compose(geo.invert(truth[j]), truth[i])
        if (i, j) == corrupt:
            H = geo.compose(np.array([[1, 0, 20.0], [0, 1, -8.0], [0, 0, 1]]), H)
        p, q = adj.grid_points(H, whs[i], whs[j])
        edges.append(adj.Edge(i, j, H, 0.9, p, q))
    return edges


def test_adjustment_of_consistent_pairs_is_exact():
    rng = np.random.default_rng(1)
    ts = make_tile_set(scene(), rng, grid=(2, 2), overlap=0.4, degrade=False)
    whs = {k: (t.shape[1], t.shape[0]) for k, t in enumerate(ts.tiles)}
    edges = _grid_edges(ts.photo_H_tile, whs, [(0, 1), (0, 2), (1, 3), (2, 3), (0, 3), (1, 2)])
    # start from a perturbed chain: the solver has to move
    Hs, kept, dropped = adj.adjust(edges, 0)
    assert dropped == [] and len(kept) == 6 and max(px for _, px in kept) < 1e-6
    for k in range(4):
        true = geo.compose(geo.invert(ts.photo_H_tile[0]), ts.photo_H_tile[k])
        c = geo.image_corners(whs[k][1], whs[k][0])
        assert np.abs(geo.project(Hs[k], c) - geo.project(true, c)).max() < 1e-6


def test_adjustment_drops_the_pair_the_others_contradict():
    rng = np.random.default_rng(2)
    ts = make_tile_set(scene(), rng, grid=(2, 2), overlap=0.4, degrade=False)
    whs = {k: (t.shape[1], t.shape[0]) for k, t in enumerate(ts.tiles)}
    pairs = [(0, 1), (0, 2), (1, 3), (2, 3), (0, 3), (1, 2)]
    for bad in pairs:
        Hs, kept, dropped = adj.adjust(_grid_edges(ts.photo_H_tile, whs, pairs, corrupt=bad), 1)
        assert [(e.i, e.j) for e, _ in dropped] == [bad]
        assert dropped[0][1] > 10 and max(px for _, px in kept) < 1e-6


def test_a_pair_without_another_path_is_kept():
    # a chain 0 - 1 - 2 with a wrong first link: nothing contradicts it, so it stays
    rng = np.random.default_rng(3)
    ts = make_tile_set(scene(), rng, grid=(1, 3), overlap=0.3, degrade=False)
    whs = {k: (t.shape[1], t.shape[0]) for k, t in enumerate(ts.tiles)}
    left_to_right = np.argsort([H[0, 2] for H in ts.photo_H_tile])
    chain = [tuple(sorted(left_to_right[k:k + 2])) for k in (0, 1)]
    edges = _grid_edges(ts.photo_H_tile, whs, chain, corrupt=chain[0])
    Hs, kept, dropped = adj.adjust(edges, chain[0][0])
    assert dropped == [] and set(Hs) == {0, 1, 2} and max(px for _, px in kept) < 1e-6


def test_overlap_box_is_the_part_of_an_image_the_other_shows():
    from ihn_cli.stitch.mosaic import MIN_CROP, overlap_box

    shift = np.array([[1, 0, -300.0], [0, 1, -20.0], [0, 0, 1]])  # image j starts at x = 300, y = 20 of i
    assert overlap_box(shift, (400, 300), (400, 300), margin=0.0) == (300, 20, 400, 300)
    assert overlap_box(shift, (400, 300), (400, 300), margin=0.05) == (280, 5, 400, 300)
    # a sliver is widened to MIN_CROP px, inside the image
    sliver = np.array([[1, 0, -390.0], [0, 1, 0], [0, 0, 1]])
    x0, y0, x1, y1 = overlap_box(sliver, (400, 300), (400, 300), margin=0.0)
    assert (x1, y0, y1) == (400, 0, 300) and x1 - x0 == MIN_CROP
    far = np.array([[1, 0, -1000.0], [0, 1, 0], [0, 0, 1]])  # no overlap: the whole image
    assert overlap_box(far, (400, 300), (400, 300)) == (0, 0, 400, 300)


def test_pair_points_are_the_keypoints_inside_the_other_image():
    H = np.array([[1, 0, -300.0], [0, 1, 0], [0, 0, 1]])
    pts = np.array([[310.0, 10], [350, 100], [399, 299], [100, 50]] + [[320 + k, 150] for k in range(10)])
    p, q = adj.pair_points(H, pts, (400, 300), (400, 300))
    assert len(p) == 13 and not (p == [100, 50]).all(1).any() and np.allclose(q, p - [300, 0])
    p, q = adj.pair_points(H, pts, (400, 300), (400, 300), max_points=8)
    assert len(p) == 8 and np.allclose(q, p - [300, 0])
    # too few keypoints: the grid over the overlap
    p, q = adj.pair_points(H, pts[:3], (400, 300), (400, 300))
    g = adj.grid_points(H, (400, 300), (400, 300))
    assert np.array_equal(p, g[0]) and np.array_equal(q, g[1])


@pytest.mark.slow
def test_plan_places_shuffled_tiles_and_reports_a_contradicted_pair():
    rng = np.random.default_rng(4)
    ts = make_tile_set(scene(), rng, grid=(2, 2), overlap=0.45, degrade=False)
    first = TruthAligner(ts.tiles, ts.photo_H_tile)
    plan(first, ts.tiles)
    assert len(first.calls) >= 5  # the diagonals overlap too: the graph has cycles
    bad = first.calls[0]
    fake = TruthAligner(ts.tiles, ts.photo_H_tile, corrupt=[bad])
    m = plan(fake, ts.tiles)
    assert [r.status for r in m.images] == ["stitched"] * 4
    assert [d["images"] for d in m.dropped_pairs] == [list(bad)]
    assert "cycle consistency" in m.dropped_pairs[0]["reason"]
    assert _corner_errors(m, ts).max() < 1e-3
    d = json.loads(json.dumps(m.to_dict()))
    assert d["mosaic_size"] == list(m.size) and len(d["pairs"]) == len(first.calls) - 1
    assert all(np.array(r["mosaic_H_image"]).shape == (3, 3) for r in d["images"])


@pytest.mark.slow
def test_an_unrelated_image_is_dropped_and_said_so():
    rng = np.random.default_rng(5)
    ts = make_tile_set(scene(), rng, grid=(1, 3), overlap=0.4, degrade=False)
    other = scene(300, 240, seed=99)
    fake = TruthAligner(ts.tiles, ts.photo_H_tile)
    m = plan(fake, ts.tiles[:2] + [other] + ts.tiles[2:])
    assert [r.status for r in m.images] == ["stitched", "stitched", "dropped", "stitched"]
    assert m.images[2].reason == "overlaps none of the other images" and m.images[2].mosaic_H is None
    assert len(fake.calls) == 2  # the unrelated image is never aligned (the fake would not know it)
    mosaic = render(m, blend="feather")
    assert mosaic.shape == (m.size[1], m.size[0], 3) and (mosaic > 0).mean() > 0.5


def test_no_two_images_overlap_is_an_input_error():
    from ihn_cli.errors import InputError

    a, b = scene(200, 160, seed=1), scene(200, 160, seed=2)
    with pytest.raises(InputError, match="no two of the images overlap"):
        plan(TruthAligner([a, b], [np.eye(3), np.eye(3)]), [a, b])


@pytest.mark.slow
def test_three_tile_mosaic_with_the_shipped_model(tmp_path):
    from ihn_cli import Aligner

    rng = np.random.default_rng(6)
    ts = make_tile_set(scene(), rng, grid=(1, 3), overlap=0.4, degrade=False)
    m = plan(Aligner.from_pretrained("ihn-1s"), ts.tiles)
    assert [r.status for r in m.images] == ["stitched"] * 3
    assert _corner_errors(m, ts).max() < 1.0
    corners = [geo.project(r.mosaic_H, geo.image_corners(r.wh[1], r.wh[0])) for r in m.images]
    assert mosaic_error(corners, ts)["mean_px"] < 0.5


@pytest.mark.slow
def test_cli_stitch_writes_the_mosaic_and_one_json_object(tmp_path):
    rng = np.random.default_rng(7)
    ts = make_tile_set(scene(), rng, grid=(1, 3), overlap=0.4, degrade=False)
    folder = tmp_path / "tiles"
    folder.mkdir()
    for k, t in enumerate(ts.tiles):
        cv2.imwrite(str(folder / f"t{k}.png"), t[:, :, ::-1])
    cv2.imwrite(str(folder / "zz_other.png"), scene(300, 240, seed=42)[:, :, ::-1])
    out = tmp_path / "mosaic.png"
    r = ihn(["stitch", str(folder), "-o", str(out)])
    assert r.exit_code == 0, r.stderr
    d = json.loads(r.stdout)
    assert [im["status"] for im in d["images"]] == ["stitched"] * 3 + ["dropped"]
    assert d["images"][3]["reason"] == "overlaps none of the other images"
    img = cv2.imread(str(out))
    assert img.shape[:2] == (d["mosaic_size"][1], d["mosaic_size"][0])
    assert all(0 < im["confidence"] <= 1 for im in d["images"][:3])


def test_cli_bad_inputs(tmp_path):
    a = tmp_path / "a.png"
    cv2.imwrite(str(a), scene(100, 80))
    r = ihn(["stitch", str(a), "-o", str(tmp_path / "m.png")])
    assert (r.exit_code, r.stderr.strip()) == (3, "Error: a mosaic needs at least two images, got 1")
    empty = tmp_path / "empty"
    empty.mkdir()
    r = ihn(["stitch", str(empty), "-o", str(tmp_path / "m.png")])
    assert r.exit_code == 3 and "no images in folder" in r.stderr
    r = ihn(["stitch", str(a), str(a), "-o", str(tmp_path / "m.xyz")])
    assert r.exit_code == 4 and r.stderr.startswith("Error: ")
    r = ihn(["stitch", str(a), str(tmp_path / "missing.png"), "-o", str(tmp_path / "m.png")])
    assert r.exit_code == 3 and "not found" in r.stderr
    r = ihn(["stitch", str(a), str(a), "-o", str(tmp_path / "m.png"), "--reference-image", "5"])
    assert r.exit_code == 2
    assert not (tmp_path / "m.png").exists()


def test_mosaic_error_is_zero_for_the_truth_whatever_the_mosaic_frame():
    rng = np.random.default_rng(8)
    ts = make_tile_set(scene(), rng, grid=(2, 3), overlap=0.3)
    G = np.array([[0.9, 0.05, 40], [-0.02, 1.1, -7], [1e-4, -5e-5, 1.0]])  # any frame for the mosaic
    true = [geo.project(geo.compose(G, H), geo.image_corners(t.shape[0], t.shape[1]))
            for H, t in zip(ts.photo_H_tile, ts.tiles)]
    assert mosaic_error(true, ts)["mean_px"] < 1e-4
    off = [c + (np.array([3.0, 0]) if k == 2 else 0) for k, c in enumerate(true)]
    assert 0.3 < mosaic_error(off, ts)["mean_px"] < 3.0
    missing = mosaic_error(true[:-1] + [None], ts)
    assert missing == {"complete": False, "placed": 5, "mean_px": None, "max_px": None}


def test_opencv_stitcher_corners_are_in_its_panorama_frame():
    # its corners, from its cameras through its warper, place a scene point seen in two tiles at
    # nearly the same panorama point (the error would be hundreds of px in a wrong frame)
    from ihn_cli.evaluate.mosaic_bench import opencv_corners
    from ihn_cli.imageio import read_image

    ts = make_tile_set(read_image(str(val_photo("gcompris_explore_monuments_3048427.jpg"))),
                       np.random.default_rng(99), grid=(2, 2))
    err = mosaic_error(opencv_corners(ts, "scans"), ts)
    assert err["complete"] and 1 < err["mean_px"] < 60, err
    # PANORAMA's own answer on these tiles depends on OpenCV's thread count (18 px with two
    # threads, 267 px with one): only that it completes is checked here.
    assert mosaic_error(opencv_corners(ts, "panorama"), ts)["complete"]


def test_cli_compare_mosaic_and_shake_usage():
    r = ihn(["compare", "--protocol", "mosaic"])
    assert r.exit_code == 2 and "give DIR" in r.stderr
    r = ihn(["compare", "/nonexistent-dir", "--protocol", "shake", "--methods", "ihn-1s,sift"])
    assert r.exit_code == 2 and "fixed methods" in r.stderr
