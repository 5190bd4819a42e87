"""Evaluation: corner-error metrics, the classical baselines, timing, and the ACE plot.

Used by ``ihn compare`` (accuracy of several methods on the same pairs) and ``ihn bench``
(speed), and usable on its own. Conventions are :mod:`ihn_cli.geometry`'s: a homography is
``tgt_H_src`` (a source pixel ``(x, y, 1)`` to the target pixel it shows), pixel centres at
integer coordinates (OpenCV's frame, so OpenCV keypoints need no shift), images are numpy
arrays ``(h, w[, c])`` in RGB order (uint8, uint16 or float in [0, 1]).

Metrics
-------
* **ACE** (average corner error) of one pair: the mean distance, in *target* pixels, between
  where the estimate and the truth send the four corners of the *source* image
  (:func:`ihn_cli.geometry.corner_error`). On real pairs it is computed at the images' full
  resolution.
* **Summary** of a set (:func:`summarize`): MACE (the mean ACE), median, p90 (numpy's linear
  interpolation), the fractions of pairs with ACE < 1 px and < 3 px, the number of failures and
  the time per pair.
* A **failure** (too few matches, no model found, a degenerate network estimate) is scored as
  the identity homography and counted, as in the papers' cumulative-error curves.

Baselines (OpenCV, fixed settings)
----------------------------------
Every baseline is a function ``(src_img, tgt_img) -> tgt_H_src (3, 3) float64 or None``;
the images are converted to 8-bit gray first.

* ``sift``: SIFT+RANSAC. ``cv2.SIFT_create()`` (OpenCV defaults), brute-force L2 matching
  (``cv2.BFMatcher``, ``knnMatch`` k=2), Lowe's ratio test 0.75, then
  ``cv2.findHomography(method=cv2.RANSAC, ransacReprojThreshold=3.0, maxIters=2000,
  confidence=0.995)``.
* ``orb``: ORB+RANSAC. ``cv2.ORB_create(nfeatures=2000)`` (other settings OpenCV's defaults:
  8 levels, scale 1.2, FAST threshold 20, a 31 px border and patch), Hamming matching, k=2,
  ratio 0.75, the same RANSAC.
* ``magsac``: SIFT+MAGSAC++. The SIFT matches above, ``cv2.findHomography(method=
  cv2.USAC_MAGSAC, ransacReprojThreshold=3.0, maxIters=2000, confidence=0.995)``.

Fewer than 4 matches after the ratio test, or no usable model (finite, invertible, the whole
source image in front of the horizon), returns None.

Timing
------
Wall time with ``time.perf_counter``, after warm-up calls, with ``torch.cuda.synchronize()``
around every measured region on CUDA. The network's time is split into encoder / correlation
volume / iterations with forward hooks on ``model.encoder`` and the estimators
(``model.est1``, ``model.est2``) during a separate pass; an estimator builds its correlation
volume inside its forward, so the volume is timed by building it again (``Estimator.volume``)
from the features the estimator received (the model files are not changed), and the
iterations are the estimator's time minus that. Peak memory is the process's peak RSS
(``getrusage``) on CPU and ``torch.cuda.max_memory_allocated`` on CUDA.
"""

from __future__ import annotations

import functools
import json
import math
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from . import geometry as geo
from .errors import EstimateError, IHNError, InputError, MatrixError, ModelError

__all__ = [
    "RATIO",
    "RANSAC_REPROJ_PX",
    "RANSAC_MAX_ITERS",
    "RANSAC_CONFIDENCE",
    "ORB_FEATURES",
    "MIN_MATCHES",
    "BASELINES",
    "BASELINE_LABELS",
    "PairSet",
    "Method",
    "corner_errors",
    "summarize",
    "sift_ransac",
    "orb_ransac",
    "sift_magsac",
    "random_texture",
    "bench_images",
    "synthetic_pairs",
    "read_homography",
    "read_gt_list",
    "resolve_method",
    "resolve_methods",
    "run_method",
    "evaluate_methods",
    "latency_stats",
    "stage_split",
    "peak_memory",
    "reset_peak_memory",
    "run_bench",
    "PALETTE",
    "render_cdf",
    "write_cdf_plot",
]

# ----------------------------------------------------------------------------------------------
# baseline settings (documented in the module docstring and the README)

RATIO = 0.75  # Lowe's ratio test
RANSAC_REPROJ_PX = 3.0  # inlier threshold, source -> target reprojection, px
RANSAC_MAX_ITERS = 2000
RANSAC_CONFIDENCE = 0.995
ORB_FEATURES = 2000
MIN_MATCHES = 4  # a homography needs 4 correspondences

# ----------------------------------------------------------------------------------------------
# metrics


def corner_errors(H_est, H_gt, src_wh) -> np.ndarray:
    """ACE of each pair.

    Args:
        H_est: ``(N, 3, 3)`` estimated ``tgt_H_src`` (a failure already replaced by the identity).
        H_gt: ``(N, 3, 3)`` ground truth.
        src_wh: one ``(w, h)`` for every pair, or a list of ``N`` of them (the source images' sizes).
    Returns:
        ``(N,)`` float64, target pixels.
    """
    H_est = np.asarray(H_est, np.float64).reshape(-1, 3, 3)
    H_gt = np.asarray(H_gt, np.float64).reshape(-1, 3, 3)
    if len(H_est) != len(H_gt):
        raise ValueError(f"{len(H_est)} estimates for {len(H_gt)} ground truths")
    sizes = [tuple(src_wh)] * len(H_est) if np.ndim(src_wh) == 1 else [tuple(s) for s in src_wh]
    out = np.empty(len(H_est), np.float64)
    for wh in set(sizes):  # one batched call per source size
        idx = [i for i, s in enumerate(sizes) if s == wh]
        w, h = wh
        out[idx] = geo.corner_error(H_est[idx], H_gt[idx], h, w)
    return out


def summarize(errors, failures: int = 0, seconds: float | None = None) -> dict:
    """Summary statistics of a list of ACEs.

    Args:
        errors: ``(N,)`` ACE per pair, px (failures included, scored as the identity).
        failures: how many of them were failures.
        seconds: total time spent on the ``N`` pairs, or None.
    Returns:
        ``{"n", "mace", "median", "p90", "under_1px", "under_3px", "failures", "ms_per_pair"}``;
        the fractions count ACE strictly below the threshold; p90 is numpy's linearly
        interpolated 90th percentile; ``ms_per_pair`` is None without ``seconds``.
    """
    e = np.asarray(errors, np.float64).ravel()
    if e.size == 0:
        raise ValueError("no errors to summarize")
    return {
        "n": int(e.size),
        "mace": float(e.mean()),
        "median": float(np.median(e)),
        "p90": float(np.percentile(e, 90)),
        "under_1px": float(np.mean(e < 1.0)),
        "under_3px": float(np.mean(e < 3.0)),
        "failures": int(failures),
        "ms_per_pair": None if seconds is None else float(seconds) * 1000.0 / e.size,
    }


# ----------------------------------------------------------------------------------------------
# baselines


def _gray(img) -> np.ndarray:
    """Any image array -> ``(h, w)`` uint8 gray."""
    from .imageio import to_uint8_rgb

    return cv2.cvtColor(to_uint8_rgb(img), cv2.COLOR_RGB2GRAY)


@functools.lru_cache(maxsize=None)
def _detector(kind: str):
    # Created once: the detectors keep no state between calls.
    if kind == "sift":
        return cv2.SIFT_create(), cv2.NORM_L2
    return cv2.ORB_create(nfeatures=ORB_FEATURES), cv2.NORM_HAMMING


def _matches(kind: str, src_img, tgt_img):
    """Ratio-test matches: ``(src_pts (M, 2), tgt_pts (M, 2))`` float32, or None when fewer than 4."""
    detector, norm = _detector(kind)
    kp_s, des_s = detector.detectAndCompute(_gray(src_img), None)
    kp_t, des_t = detector.detectAndCompute(_gray(tgt_img), None)
    if des_s is None or des_t is None or len(kp_s) < MIN_MATCHES or len(kp_t) < 2:
        return None
    knn = cv2.BFMatcher(norm).knnMatch(des_s, des_t, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
    if len(good) < MIN_MATCHES:
        return None
    src_pts = np.float32([kp_s[m.queryIdx].pt for m in good])
    tgt_pts = np.float32([kp_t[m.trainIdx].pt for m in good])
    return src_pts, tgt_pts


def _fit(matches, method: int, src_shape) -> np.ndarray | None:
    """The homography of the matches, or None when there is none or it is unusable: not finite,
    singular, or sending part of the source image through the horizon (w <= 0 at a corner)."""
    if matches is None:
        return None
    H, _ = cv2.findHomography(matches[0], matches[1], method, RANSAC_REPROJ_PX,
                              maxIters=RANSAC_MAX_ITERS, confidence=RANSAC_CONFIDENCE)
    if H is None or H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return None
    H = geo.normalize(H)
    if abs(np.linalg.det(H)) < 1e-12:
        return None
    h, w = src_shape[:2]
    corners_w = np.c_[geo.image_corners(h, w), np.ones(4)] @ H[2]
    if np.any(corners_w <= 1e-9):  # w is affine in (x, y): positive at the corners = on the whole image
        return None
    return H


def sift_ransac(src_img, tgt_img) -> np.ndarray | None:
    """SIFT + ratio 0.75 + RANSAC (3 px, 2000 iterations, confidence 0.995): ``tgt_H_src`` or None."""
    return _fit(_matches("sift", src_img, tgt_img), cv2.RANSAC, np.shape(src_img))


def orb_ransac(src_img, tgt_img) -> np.ndarray | None:
    """ORB (2000 features) + Hamming ratio 0.75 + RANSAC as :func:`sift_ransac`: ``tgt_H_src`` or None."""
    return _fit(_matches("orb", src_img, tgt_img), cv2.RANSAC, np.shape(src_img))


def sift_magsac(src_img, tgt_img) -> np.ndarray | None:
    """SIFT + ratio 0.75 + MAGSAC++ (``cv2.USAC_MAGSAC``, 3 px, 2000 iterations, 0.995): ``tgt_H_src`` or None."""
    return _fit(_matches("sift", src_img, tgt_img), cv2.USAC_MAGSAC, np.shape(src_img))


#: Baseline name -> function ``(src_img, tgt_img) -> tgt_H_src or None``.
BASELINES: dict[str, Callable] = {"sift": sift_ransac, "orb": orb_ransac, "magsac": sift_magsac}
#: Baseline name -> the name shown in tables and plots.
BASELINE_LABELS = {"sift": "SIFT+RANSAC", "orb": "ORB+RANSAC", "magsac": "SIFT+MAGSAC++"}


# ----------------------------------------------------------------------------------------------
# pair sets


@dataclass
class PairSet:
    """Image pairs with ground truth.

    Attributes:
        src, tgt: lists of ``N`` image arrays (any size; RGB uint8 for synthetic pairs).
        H_gt: ``(N, 3, 3)`` float64 ground-truth ``tgt_H_src`` in the images' own pixels.
        names: one label per pair, for messages.
        info: how the set was made (JSON-able), reported as is.
    """

    src: list
    tgt: list
    H_gt: np.ndarray
    names: list[str]
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.src)

    @property
    def src_wh(self) -> list[tuple[int, int]]:
        return [(int(s.shape[1]), int(s.shape[0])) for s in self.src]


def random_texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    """A ``(h, w, 3)`` uint8 RGB image of random texture at several scales (noise blurred with
    sigmas 1, 3 and 8, summed and stretched): corners and blobs for feature detectors."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w, 3), np.float32)
    for sigma, weight in ((1.0, 0.5), (3.0, 1.0), (8.0, 1.5)):
        noise = rng.random((h, w, 3), dtype=np.float32)
        acc += weight * cv2.GaussianBlur(noise, (0, 0), sigma)
    lo, hi = np.percentile(acc, (1, 99))
    return np.clip((acc - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)


def bench_images(folder: str | None = None) -> tuple[list[np.ndarray], str]:
    """The 320x240 images ``ihn bench`` cuts its pairs from, and where they came from.

    ``folder`` given: its images (``data.load_folder``). Else the bundled example photograph
    ``examples/coffee_tgt.jpg`` when this is a source checkout, else :func:`random_texture`.
    """
    from . import data

    if folder is not None:
        images, _ = data.load_folder(folder)
        return images, folder
    example = Path(__file__).resolve().parents[2] / "examples" / "coffee_tgt.jpg"
    if example.is_file():
        try:
            img = data._read_rgb(str(example))
            return [cv2.resize(img, data.BASE_WH, interpolation=cv2.INTER_AREA)], "examples/coffee_tgt.jpg"
        except IHNError:
            pass
    w, h = data.BASE_WH
    return [random_texture(h, w)], "random texture"


def synthetic_pairs(images: list[np.ndarray], per_image: int, seed: int, *, rho: float = 32.0, size: int = 128,
                    limit: int | None = None, moving_objects: bool = False) -> PairSet:
    """The paper's protocol (``data.eval_pairs``): ``per_image`` pairs from each 320x240 image.

    Args:
        images: RGB uint8 images, 320x240 (``data.load_folder``).
        per_image, seed: as ``data.eval_pairs``; the set is a pure function of them.
        rho: maximum corner shift, px; size: the crops' side.
        limit: keep only the first ``limit`` pairs.
        moving_objects: paste 1-3 patches of other images onto each source (the IHN-mov setting; the
            same pairs as ``ihn train --moving-objects``'s validation).
    Returns:
        a :class:`PairSet` of ``size x size`` uint8 RGB pairs, ground truth from the displacements.
    Raises:
        InputError: ``rho`` too large for the images.
    """
    from . import data

    try:
        opts = data.PairOptions(size=size, rho=rho, moving_objects=moving_objects)
        src, tgt, disp = data.eval_pairs(images, per_image, seed, opts)
    except ValueError as e:
        raise InputError(f"cannot make pairs: {e}") from None
    if limit is not None:
        src, tgt, disp = src[:limit], tgt[:limit], disp[:limit]
    to_u8 = lambda x: np.ascontiguousarray(np.round(x.transpose(1, 2, 0) * 255.0).astype(np.uint8))  # noqa: E731
    H_gt = geo.disp_to_H(disp.astype(np.float64), size, size)
    names = [f"image {i // per_image} pair {i % per_image}" for i in range(len(src))]
    info = {"protocol": "synthetic", "rho": float(rho), "size": int(size), "pairs_per_image": int(per_image),
            "seed": int(seed), "images": len(images), "moving_objects": bool(moving_objects)}
    return PairSet([to_u8(s) for s in src], [to_u8(t) for t in tgt], H_gt, names, info)


# ----------------------------------------------------------------------------------------------
# ground truth files

# Node names tried first when an OpenCV FileStorage file holds several 3x3 matrices.
_GT_NODE_NAMES = ("homography", "h", "tgt_h_src", "h1to2", "h12", "h_1_2")


def read_homography(path) -> np.ndarray:
    """Read a ground-truth homography file.

    Formats (chosen by extension, else by content):

    * OpenCV FileStorage XML / YAML (``.xml``, ``.yml``, ``.yaml``): the one 3x3 matrix node in
      it (an ``opencv-matrix`` or a list of 9 numbers); with several, the one named
      ``homography``, ``H``, ``tgt_H_src``, ``H1to2``, ...
    * JSON (``.json``): ``ihn align``'s object (its ``homography`` field) or a bare 3x3 list.
    * Plain text (anything else, e.g. Oxford's ``H1to2p``): 9 whitespace-separated numbers,
      row-major; ``#`` starts a comment.

    The matrix is taken as ``tgt_H_src`` in the images' own pixels, as is.

    Returns:
        ``(3, 3)`` float64, normalised to ``H[2, 2] = 1`` when that entry is not 0.
    Raises:
        InputError: the file is missing or unreadable. MatrixError: it holds no usable matrix.
    """
    from .render import check_homography

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"ground-truth file not found: '{p}'") from None
    except IsADirectoryError:
        raise InputError(f"ground-truth file '{p}' is a directory") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read ground-truth file '{p}': {getattr(e, 'strerror', None) or e}") from None
    ext = p.suffix.lower()
    head = text.lstrip()[:16]
    if ext in (".xml", ".yml", ".yaml") or head.startswith(("<?xml", "%YAML", "<opencv_storage")):
        H = _read_filestorage(text, p)
    elif ext == ".json" or head.startswith(("{", "[")):
        H = _read_json(text, p)
    else:
        H = _read_plain(text, p)
    try:
        H = check_homography(H)
    except MatrixError as e:
        raise MatrixError(f"ground truth '{p}': {e.message}") from None
    return geo.normalize(H) if H[2, 2] != 0 else H


def _read_filestorage(text: str, p: Path) -> np.ndarray:
    from .imageio import _quiet_cv2

    where = f"ground truth '{p}'"
    with _quiet_cv2():
        try:
            fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        except Exception:  # cv2.error, or SystemError wrapping it for a parse failure
            raise MatrixError(f"{where} is not a valid OpenCV FileStorage XML/YAML file") from None
    try:
        if not fs.isOpened():
            raise MatrixError(f"{where} is not a valid OpenCV FileStorage XML/YAML file")
        found = {}
        for key in fs.root().keys():
            m = _node_matrix(fs.getNode(key))
            if m is not None and m.shape == (3, 3):
                found[key] = m
    finally:
        fs.release()
    if not found:
        raise MatrixError(f"{where} has no 3x3 matrix")
    if len(found) == 1:
        return next(iter(found.values()))
    for want in _GT_NODE_NAMES:
        for key, m in found.items():
            if key.lower() == want:
                return m
    raise MatrixError(f"{where} has several 3x3 matrices ({', '.join(found)}); name the homography 'H'")


def _node_matrix(node) -> np.ndarray | None:
    """A FileNode as a float64 array: an ``opencv-matrix`` map, or a sequence of 9 numbers; else None."""
    try:
        if node.isMap():
            m = node.mat()
            return None if m is None else np.asarray(m, np.float64).reshape(m.shape[0], -1)
        if node.isSeq() and node.size() == 9:
            vals = [node.at(i) for i in range(9)]
            if all(v.isReal() or v.isInt() for v in vals):
                return np.array([v.real() for v in vals], np.float64).reshape(3, 3)
    except cv2.error:
        return None
    return None


def _read_json(text: str, p: Path) -> np.ndarray:
    where = f"ground truth '{p}'"
    try:
        obj = json.loads(text)
    except ValueError as e:
        raise MatrixError(f"{where} is not valid JSON: {e}") from None
    if isinstance(obj, dict):
        if "homography" not in obj:
            raise MatrixError(f"{where} has no \"homography\" field")
        obj = obj["homography"]
    ok = isinstance(obj, list) and len(obj) == 3 and all(
        isinstance(r, list) and len(r) == 3 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r)
        for r in obj)
    if not ok:
        raise MatrixError(f"{where}: \"homography\" is not a 3x3 list of numbers")
    return np.array(obj, np.float64)


def _read_plain(text: str, p: Path) -> np.ndarray:
    tokens = [t for line in text.splitlines() for t in line.split("#", 1)[0].split()]
    if len(tokens) != 9:
        raise MatrixError(f"ground truth '{p}' must hold 9 numbers (a 3x3 matrix), found {len(tokens)} values")
    try:
        return np.array([float(t) for t in tokens], np.float64).reshape(3, 3)
    except ValueError:
        raise MatrixError(f"ground truth '{p}' holds something that is not a number") from None


def read_gt_list(list_file) -> PairSet:
    """Real pairs with ground truth from a list file, at the images' full resolution.

    Each line is ``SRC<TAB>TGT<TAB>H_FILE`` (blank lines and ``#`` comments skipped); relative
    paths are relative to the list file's folder. ``H_FILE`` is read by :func:`read_homography`.

    Raises:
        InputError: a missing list, a malformed line, an unreadable image. MatrixError: a bad H_FILE.
    """
    from .imageio import read_image

    lf = Path(list_file)
    try:
        lines = lf.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise InputError(f"ground-truth list not found: '{lf}'") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read ground-truth list '{lf}': {getattr(e, 'strerror', None) or e}") from None
    base = lf.parent
    src, tgt, Hs, names = [], [], [], []
    for lineno, raw in enumerate(lines, 1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        cols = raw.rstrip("\r\n").split("\t")
        if len(cols) != 3 or not all(c.strip() for c in cols):
            raise InputError(f"{lf}:{lineno}: expected SRC<TAB>TGT<TAB>H_FILE, got {len(cols)} column(s)")
        paths = [c.strip() if Path(c.strip()).is_absolute() else str(base / c.strip()) for c in cols]
        try:
            src.append(read_image(paths[0]))
            tgt.append(read_image(paths[1]))
        except InputError as e:
            raise InputError(f"{lf}:{lineno}: {e.message}", hint=e.hint) from None
        Hs.append(read_homography(paths[2]))
        names.append(f"line {lineno}")
    if not src:
        raise InputError(f"ground-truth list '{lf}' has no pairs")
    info = {"protocol": "ground truth", "list": str(lf)}
    return PairSet(src, tgt, np.stack(Hs), names, info)


# ----------------------------------------------------------------------------------------------
# methods


@dataclass
class Method:
    """A method to evaluate: an IHN aligner or a baseline function.

    Attributes:
        spec: as given (``ihn-1s``, ``ihn:PATH``, ``sift``, ``orb``, ``magsac``).
        label: the name in tables and plots.
        aligner: the :class:`ihn_cli.api.Aligner` of an IHN method, else None.
        estimate: a baseline's function, else None.
        options: keyword options of ``Aligner.align_batch`` (``refine``, ``init``, ``passes``) for IHN methods.
    """

    spec: str
    label: str
    aligner: object = None
    estimate: Callable | None = None
    options: dict = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return "ihn" if self.aligner is not None else "baseline"


# IHN method suffixes: ``ihn-1s+ecc`` = the network then ECC refinement; ``+features`` = SIFT start.
METHOD_SUFFIXES = {"ecc": {"refine": "ecc"}, "features": {"init": "features"}, "auto": {"init": "auto"},
                   **{f"p{n}": {"passes": n} for n in range(2, 9)}}  # ``+p2``: two network passes


def resolve_method(spec: str, *, device="auto", precision: str = "fp32", iters: int | None = None) -> Method:
    """A method from its name: a baseline (``sift``, ``orb``, ``magsac``), a registered model
    (``ihn-1s``, ... see ``ihn models``) or ``ihn:PATH`` (a weights file); an IHN method may end in
    ``+ecc`` (refine with ECC), ``+features`` or ``+auto`` (the ``--init`` modes), ``+p2`` .. ``+p8``
    (network passes), e.g. ``ihn-1s+ecc``, ``ihn-1s+p2+ecc``.

    Raises:
        ModelError: an unknown name, or a registered model without trained weights.
        WeightsError: a bad weights file.
    """
    from .api import Aligner

    spec = spec.strip()
    if spec in BASELINES:
        return Method(spec, BASELINE_LABELS[spec], estimate=BASELINES[spec])
    base, suffixes = spec, []
    while "+" in base and base.rsplit("+", 1)[1] in METHOD_SUFFIXES:
        base, suffix = base.rsplit("+", 1)
        suffixes.insert(0, suffix)
    if suffixes:
        method = resolve_method(base, device=device, precision=precision, iters=iters)
        if method.aligner is None:
            raise ModelError(f"'{spec}': the suffixes +ecc, +features, +auto, +pN apply to IHN methods only")
        options = {k: v for suffix in suffixes for k, v in METHOD_SUFFIXES[suffix].items()}
        return Method(spec, f"{method.label}+{'+'.join(suffixes)}", aligner=method.aligner, options=options)
    if spec.startswith("ihn:"):
        path = spec[len("ihn:"):]
        if not path:
            raise ModelError("method 'ihn:' needs a weights file: ihn:PATH")
        aligner = Aligner.from_file(path, device=device, precision=precision, iters=iters)
        return Method(spec, Path(path).stem, aligner=aligner)
    from .weights import list_models

    if spec not in list_models():
        raise ModelError(f"unknown method '{spec}'", hint=_methods_hint())
    try:
        aligner = Aligner.from_pretrained(spec, device=device, precision=precision, iters=iters)
    except ModelError as e:
        if "no trained weights" not in e.message:
            raise
        raise ModelError(e.message, hint="train it with `ihn train`, or name a weights file: ihn:PATH") from None
    return Method(spec, spec, aligner=aligner)


def _methods_hint() -> str:
    try:
        from .weights import list_models

        models = ", ".join(list_models())
    except IHNError:
        models = "see `ihn models`"
    return f"methods: {', '.join(BASELINES)}, a model ({models}) or ihn:WEIGHTS_FILE"


def resolve_methods(text: str, **kw) -> list[Method]:
    """Comma-separated method names -> methods (see :func:`resolve_method`), in order.

    Raises InputError for an empty list or a name given twice, and what :func:`resolve_method` raises.
    """
    specs = [s.strip() for s in text.split(",")]
    if not any(specs):
        raise InputError("no methods given", hint=_methods_hint())
    if not all(specs):
        raise InputError(f"empty method name in '{text}'")
    dup = sorted({s for s in specs if specs.count(s) > 1})
    if dup:
        raise InputError(f"method '{dup[0]}' given twice")
    return [resolve_method(s, **kw) for s in specs]


def _estimate_once(method: Method, src, tgt, iters) -> None:
    try:
        if method.aligner is not None:
            method.aligner.align_batch([(src, tgt)], iters=iters, on_error="return")
        else:
            method.estimate(src, tgt)
    except cv2.error:
        pass


def run_method(method: Method, pairs: PairSet, *, iters: int | None = None, batch_size: int = 1,
               progress: Callable[[int], None] | None = None, warmup: bool = True):
    """Estimate every pair of ``pairs`` with ``method``.

    Args:
        iters: network iterations (IHN only; default the aligner's).
        batch_size: pairs per network forward (IHN only).
        progress: called with the number of pairs just finished.
        warmup: estimate the first pair once, untimed, before the timed run.
    Returns:
        ``(H (N, 3, 3) float64 with failures as the identity, failed (N,) bool, seconds)``:
        ``seconds`` is the wall time of the estimates alone (IHN: preprocessing, network and
        conversion of each chunk; baselines: gray conversion, features, matching, fit).
    Raises:
        InputError for an image the network cannot take (anything but EstimateError).
    """
    n = len(pairs)
    H = np.tile(np.eye(3), (n, 1, 1))
    failed = np.zeros(n, bool)
    seconds = 0.0
    if warmup and n:
        # One untimed estimate first, so that one-time costs (allocator, oneDNN kernels) stay out of ms/pair.
        _estimate_once(method, pairs.src[0], pairs.tgt[0], iters)
    if method.aligner is not None:
        for start in range(0, n, batch_size):
            idx = list(range(start, min(start + batch_size, n)))
            chunk = [(pairs.src[i], pairs.tgt[i]) for i in idx]
            t0 = time.perf_counter()
            results = method.aligner.align_batch(chunk, iters=iters, batch_size=len(chunk), on_error="return",
                                                 **method.options)
            seconds += time.perf_counter() - t0
            for i, r in zip(idx, results):
                if isinstance(r, EstimateError):
                    failed[i] = True
                elif isinstance(r, IHNError):
                    raise type(r)(f"{pairs.names[i]}: {r.message}", hint=r.hint)
                else:
                    H[i] = r.tgt_H_src
            if progress:
                progress(len(idx))
    else:
        for i in range(n):
            t0 = time.perf_counter()
            try:
                est = method.estimate(pairs.src[i], pairs.tgt[i])
            except cv2.error:  # OpenCV gave up on this pair: a failure like any other
                est = None
            seconds += time.perf_counter() - t0
            if est is None:
                failed[i] = True
            else:
                H[i] = est
            if progress:
                progress(1)
    return H, failed, seconds


def evaluate_methods(methods: Sequence[Method], pairs: PairSet, *, iters: int | None = None, batch_size: int = 1,
                     progress_factory: Callable | None = None) -> list[dict]:
    """Run and score every method on the same pairs.

    Args:
        progress_factory: ``(method) -> callback(n_done)`` for a progress display, or None.
    Returns:
        one dict per method: ``{"method", "label", "kind", **summarize(...), "ace": [per-pair ACE]}``
        (plus ``"batch_size"`` and ``"iters"`` for IHN methods).
    """
    out = []
    wh = pairs.src_wh
    for m in methods:
        cb = progress_factory(m) if progress_factory else None
        H, failed, seconds = run_method(m, pairs, iters=iters, batch_size=batch_size, progress=cb)
        ace = corner_errors(H, pairs.H_gt, wh)
        rec = {"method": m.spec, "label": m.label, "kind": m.kind}
        rec.update(summarize(ace, int(failed.sum()), seconds))
        if m.aligner is not None:
            rec["batch_size"] = int(batch_size)
            rec["iters"] = int(iters if iters is not None else m.aligner.iters)
        rec["ace"] = [round(float(v), 5) for v in ace]
        out.append(rec)
    return out


# ----------------------------------------------------------------------------------------------
# timing


def _sync(device) -> None:
    import torch

    if getattr(device, "type", str(device)).startswith("cuda"):
        torch.cuda.synchronize(device)


def latency_stats(ms) -> dict:
    """``{"mean", "median", "p90", "min"}`` of a list of latencies (ms)."""
    a = np.asarray(ms, np.float64)
    return {"mean": float(a.mean()), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "min": float(a.min())}


def _time_each(fn, items, device=None) -> np.ndarray:
    """Call ``fn(*item)`` for each item; wall time of each call in ms (synchronised on CUDA)."""
    out = []
    for item in items:
        _sync(device)
        t0 = time.perf_counter()
        fn(*item)
        _sync(device)
        out.append((time.perf_counter() - t0) * 1000.0)
    return np.asarray(out)


class _StageClock:
    """Forward hooks that add up the time spent in ``model.encoder`` and the estimators, and keep
    the features each estimator received (to time its correlation volume afterwards)."""

    def __init__(self, model, device):
        self.device = device
        self.totals = {"encoder": 0.0, "estimator": 0.0}
        self.features = []  # (estimator, feat_s, feat_t) per estimator call
        self._start = {}
        self._handles = []
        parts = [("encoder", model.encoder), ("estimator", model.est1), ("estimator", getattr(model, "est2", None))]
        for stage, module in parts:
            if module is None:
                continue
            self._handles.append(module.register_forward_pre_hook(self._pre(stage, module)))
            self._handles.append(module.register_forward_hook(self._post(stage)))

    def _pre(self, stage, module):
        def hook(mod, args):
            if stage == "estimator":
                self.features.append((module, args[0], args[1]))
            _sync(self.device)
            self._start[stage] = time.perf_counter()

        return hook

    def _post(self, stage):
        def hook(mod, args, output):
            _sync(self.device)
            self.totals[stage] += time.perf_counter() - self._start.pop(stage)

        return hook

    def remove(self):
        for h in self._handles:
            h.remove()


def stage_split(aligner, pairs: PairSet, *, iters: int | None = None) -> dict:
    """Median time per pair (ms) of each part of the network, one pair at a time.

    A separate pass with forward hooks on ``model.encoder`` / ``model.est1`` (/ ``est2``); the
    correlation volume is timed by building it again (``Estimator.volume``) from the features each
    estimator received, under the same autocast, and the iterations are the estimator's time
    minus it. ``other`` is the rest of ``Aligner.align``: resizing, DLT and the frame change.

    Returns:
        ``{"encoder", "corr", "iters", "other", "total"}`` (medians over the pairs, ms; the parts'
        medians need not add up to the total's exactly).
    """
    import torch

    dev = aligner.device
    autocast = dict(device_type=dev.type, dtype=torch.bfloat16, enabled=aligner.precision == "bf16")
    rows = {k: [] for k in ("encoder", "corr", "iters", "other", "total")}
    clock = _StageClock(aligner.model, dev)
    try:
        for s, t in zip(pairs.src, pairs.tgt):
            clock.totals = {"encoder": 0.0, "estimator": 0.0}
            clock.features = []
            _sync(dev)
            t0 = time.perf_counter()
            try:
                aligner.align(s, t, iters=iters)
            except EstimateError:
                pass  # a random-init network may answer nonsense; its time still counts
            _sync(dev)
            total = time.perf_counter() - t0
            corr = 0.0
            with torch.inference_mode(), torch.autocast(**autocast):
                for est, fs, ft in clock.features:
                    _sync(dev)
                    c0 = time.perf_counter()
                    est.volume(fs, ft)
                    _sync(dev)
                    corr += time.perf_counter() - c0
            enc, est = clock.totals["encoder"], clock.totals["estimator"]
            rows["encoder"].append(enc)
            rows["corr"].append(min(corr, est))
            rows["iters"].append(max(est - corr, 0.0))
            rows["other"].append(max(total - enc - est, 0.0))
            rows["total"].append(total)
    finally:
        clock.remove()
    return {k: float(np.median(v)) * 1000.0 for k, v in rows.items()}


def reset_peak_memory(device) -> None:
    """Start a new CUDA peak-memory count (nothing to do on CPU: RSS peaks cannot be reset)."""
    import torch

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak_memory(device) -> dict:
    """``{"what", "mib"}``: CUDA's ``max_memory_allocated`` since the last reset on CUDA, else the
    process's peak resident set size (whole process lifetime, everything in it)."""
    import torch

    if device.type == "cuda":
        return {"what": "CUDA max memory allocated", "mib": torch.cuda.max_memory_allocated(device) / 2**20}
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss_bytes = rss if sys.platform == "darwin" else rss * 1024  # Linux reports KiB, macOS bytes
    return {"what": "process peak RSS", "mib": rss_bytes / 2**20}


def run_bench(aligner, pairs: PairSet, *, warmup: int = 5, iters: int | None = None, batch_size: int = 1,
              baseline: bool = True, split: bool = True) -> dict:
    """Time ``aligner`` on ``pairs`` (and SIFT+RANSAC on the same pairs).

    Order: ``warmup`` untimed pairs; each pair in sequence through ``Aligner.align`` (batch 1,
    end to end: resize, network, frame change); the stage split (:func:`stage_split`); with
    ``batch_size`` > 1, ``Aligner.align_batch`` over the pairs (cycled to whole batches) after one
    untimed batch; SIFT+RANSAC after its own warm-up.

    Returns:
        a JSON-able dict: ``latency_ms`` (mean, median, p90, min), ``fps`` (1000 / mean latency),
        ``split_ms``, ``batched`` (``{"batch_size", "pairs_per_s"}`` or None), ``peak_memory``,
        ``baseline`` (SIFT's ``latency_ms``, ``fps``, ``failures``) or None, ``ratio``
        (IHN fps / SIFT fps) or None.
    """
    dev = aligner.device
    items = list(zip(pairs.src, pairs.tgt))
    warm = [items[i % len(items)] for i in range(warmup)]
    reset_peak_memory(dev)

    def align(s, t):
        try:
            aligner.align(s, t, iters=iters)
        except EstimateError:
            pass  # untrained networks may give degenerate answers; speed is what is measured

    _time_each(align, warm, dev)
    lat = _time_each(align, items, dev)
    out = {"latency_ms": latency_stats(lat), "fps": 1000.0 / float(lat.mean())}
    out["split_ms"] = stage_split(aligner, pairs, iters=iters) if split else None

    out["batched"] = None
    if batch_size > 1:
        n = math.ceil(len(items) / batch_size) * batch_size
        cycled = [items[i % len(items)] for i in range(n)]
        aligner.align_batch(cycled[:batch_size], iters=iters, batch_size=batch_size, on_error="return")
        _sync(dev)
        t0 = time.perf_counter()
        aligner.align_batch(cycled, iters=iters, batch_size=batch_size, on_error="return")
        _sync(dev)
        out["batched"] = {"batch_size": int(batch_size), "pairs": n, "pairs_per_s": n / (time.perf_counter() - t0)}
    out["peak_memory"] = peak_memory(dev)

    out["baseline"] = out["ratio"] = None
    if baseline:
        for s, t in warm:
            sift_ransac(s, t)
        results = []

        def sift(s, t):
            results.append(sift_ransac(s, t))

        sl = _time_each(sift, items)
        out["baseline"] = {"method": "sift", "label": BASELINE_LABELS["sift"], "latency_ms": latency_stats(sl),
                           "fps": 1000.0 / float(sl.mean()), "failures": sum(r is None for r in results)}
        out["ratio"] = out["fps"] / out["baseline"]["fps"]
    return out


# ----------------------------------------------------------------------------------------------
# the cumulative ACE plot (the paper's Fig. 4), drawn with OpenCV

#: Curve colours (RGB), in method order.
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]

_X_MIN, _X_MAX = 0.1, 100.0  # the plot's ACE range, px (log scale)


def render_cdf(curves: Sequence[tuple[str, Sequence[float]]], *, size=(1200, 800), title: str | None = None,
               subtitle: str | None = None) -> np.ndarray:
    """The cumulative distribution of ACE, one curve per method, as an image.

    Args:
        curves: ``(legend text, ACEs)`` per method; the curve at x is the fraction of pairs with
            ACE <= x. ACEs below 0.1 px count from the left edge; above 100 px the curve stays below 1.
        size: ``(w, h)`` of the image.
        title, subtitle: drawn above the plot.
    Returns:
        ``(h, w, 3)`` uint8 RGB, white background, drawn at twice the size and reduced (smooth edges).
    """
    ss = 2  # supersampling factor
    W, H = size[0] * ss, size[1] * ss
    img = np.full((H, W, 3), 255, np.uint8)
    font, font_bold = cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX
    left, right, top, bottom = 105 * ss, 30 * ss, (95 if subtitle else 70) * ss, 80 * ss
    x0, x1, y0, y1 = left, W - right, top, H - bottom  # plot area; y0 is the top (fraction 1)
    lx0, lx1 = math.log10(_X_MIN), math.log10(_X_MAX)

    def px(e):
        return x0 + (math.log10(min(max(e, _X_MIN), _X_MAX)) - lx0) / (lx1 - lx0) * (x1 - x0)

    def py(f):
        return y1 - f * (y1 - y0)

    def text(s, org, scale, color=(40, 40, 40), thick=1, f=font, anchor="l"):
        (tw, th), _ = cv2.getTextSize(s, f, scale * ss, thick * ss)
        x, y = org
        if anchor == "c":
            x -= tw / 2
        elif anchor == "r":
            x -= tw
        cv2.putText(img, s, (int(round(x)), int(round(y))), f, scale * ss, color, thick * ss, cv2.LINE_AA)
        return tw, th

    # Grid: minor lines at 2..9 x 10^k, major ones at each decade and every 0.2 of the fraction.
    for k in range(int(lx0), int(lx1)):
        for m in range(2, 10):
            x = int(round(px(m * 10.0**k)))
            cv2.line(img, (x, y0), (x, y1), (238, 238, 238), ss, cv2.LINE_AA)
    for f in np.linspace(0, 1, 11):
        cv2.line(img, (x0, int(round(py(f)))), (x1, int(round(py(f)))), (238, 238, 238), ss, cv2.LINE_AA)
    for e in (0.1, 1, 10, 100):
        x = int(round(px(e)))
        cv2.line(img, (x, y0), (x, y1), (205, 205, 205), ss, cv2.LINE_AA)
        cv2.line(img, (x, y1), (x, y1 + 6 * ss), (60, 60, 60), ss, cv2.LINE_AA)
        text(f"{e:g}", (x, y1 + 28 * ss), 0.62, anchor="c")
    for f in np.linspace(0, 1, 6):
        y = int(round(py(f)))
        cv2.line(img, (x0, y), (x1, y), (205, 205, 205), ss, cv2.LINE_AA)
        cv2.line(img, (x0 - 6 * ss, y), (x0, y), (60, 60, 60), ss, cv2.LINE_AA)
        text(f"{f:.1f}", (x0 - 12 * ss, y + 7 * ss), 0.62, anchor="r")
    cv2.rectangle(img, (x0, y0), (x1, y1), (60, 60, 60), ss, cv2.LINE_AA)

    # Axis labels; the y label is drawn on its own strip and turned a quarter.
    text("average corner error (px, log scale)", ((x0 + x1) / 2, H - 22 * ss), 0.7, anchor="c")
    label = "fraction of pairs"
    (tw, th), base = cv2.getTextSize(label, font, 0.7 * ss, ss)
    strip = np.full((th + base + 8 * ss, tw + 8 * ss, 3), 255, np.uint8)
    cv2.putText(strip, label, (4 * ss, th + 4 * ss), font, 0.7 * ss, (40, 40, 40), ss, cv2.LINE_AA)
    strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
    sy = (y0 + y1) // 2 - strip.shape[0] // 2
    sx = 18 * ss
    img[sy : sy + strip.shape[0], sx : sx + strip.shape[1]] = np.minimum(
        img[sy : sy + strip.shape[0], sx : sx + strip.shape[1]], strip)
    if title:
        text(title, (x0, 38 * ss), 0.85, color=(20, 20, 20), f=font_bold)
    if subtitle:
        text(subtitle, (x0, 66 * ss), 0.58, color=(90, 90, 90))

    # Curves: the empirical CDF as steps, sub-pixel precise (shift=4: coordinates in 1/16 px).
    colors = [tuple(int(c) for c in PALETTE[i % len(PALETTE)]) for i in range(len(curves))]
    drawn = []  # each curve's vertices, for placing the legend
    for (_, errs), color in zip(curves, colors):
        e = np.sort(np.asarray(errs, np.float64))
        n = len(e)
        if n == 0:
            continue
        pts = [(px(_X_MIN), py(0.0))]
        for i, v in enumerate(e):
            if v > _X_MAX:
                break
            x = px(v)
            pts += [(x, py(i / n)), (x, py((i + 1) / n))]
        pts.append((px(_X_MAX), pts[-1][1]))
        # Dense samples along the curve, so that long flat or steep runs count for the legend too.
        p = np.array(pts)
        seg = [np.linspace(a, b, max(2, int(np.abs(b - a).max() // (4 * ss)) + 1)) for a, b in zip(p[:-1], p[1:])]
        drawn.append(np.concatenate(seg))
        arr = np.round(p * 16).astype(np.int32)
        cv2.polylines(img, [arr], False, color, 3 * ss, cv2.LINE_AA, shift=4)

    # Legend inside the plot, where the fewest curve points fall: lower right first (empty for
    # accurate methods), then the other corners and middles; translucent, in case none is empty.
    if curves:
        scale = 0.6
        row = 30 * ss
        widths = [cv2.getTextSize(lbl, font, scale * ss, ss)[0][0] for lbl, _ in curves]
        bw = max(widths) + 70 * ss
        bh = row * len(curves) + 14 * ss
        pad = 14 * ss
        xs = [x1 - pad - bw, (x0 + x1 - bw) // 2, x0 + pad]
        boxes = [(x, y1 - pad - bh) for x in xs] + [(x, y0 + pad) for x in xs[::-1]]
        counts = [sum(int(np.sum((p[:, 0] >= bx) & (p[:, 0] <= bx + bw) & (p[:, 1] >= by) & (p[:, 1] <= by + bh)))
                      for p in drawn) for bx, by in boxes]
        bx0, by0 = boxes[int(np.argmin(counts))]
        bx1, by1 = bx0 + bw, by0 + bh
        region = img[by0:by1, bx0:bx1]
        region[:] = (0.2 * region + 0.8 * 255).astype(np.uint8)
        cv2.rectangle(img, (bx0, by0), (bx1, by1), (190, 190, 190), ss, cv2.LINE_AA)
        for k, ((lbl, _), color) in enumerate(zip(curves, colors)):
            cy = by0 + 7 * ss + row * k + row // 2
            cv2.line(img, (bx0 + 12 * ss, cy), (bx0 + 46 * ss, cy), color, 3 * ss, cv2.LINE_AA)
            text(lbl, (bx0 + 56 * ss, cy + 7 * ss), scale)

    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def write_cdf_plot(path, results: Sequence[dict], *, subtitle: str | None = None, size=(1200, 800)) -> None:
    """Write the ACE plot of :func:`evaluate_methods`' results (legend: label and MACE) as an image
    file, atomically (``imageio.write_image``). Raises OutputError."""
    from .imageio import write_image

    curves = [(f"{r['label']}  (MACE {r['mace']:.2f} px)", r["ace"]) for r in results]
    img = render_cdf(curves, size=size, title="Cumulative distribution of the average corner error",
                     subtitle=subtitle)
    write_image(path, img)
