"""Pair sets with ground truth: synthetic pairs (the paper's protocol), full-resolution pairs
(:mod:`ihn_cli.evaluate.fullres_protocol`), wide-baseline pairs (:mod:`ihn_cli.evaluate.wide_protocol`), real
pairs from a list file, and the images ``ihn bench`` cuts its pairs from."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .. import geometry as geo
from ..errors import IHNError, InputError
from ..homography_files import read_homography
from ..textfiles import read_text

__all__ = ["PairSet", "random_texture", "bench_images", "synthetic_pairs", "fullres_pair_set", "wide_pair_set",
           "read_photos", "read_gt_list"]


@dataclass
class PairSet:
    """Image pairs with ground truth.

    Attributes:
        src, tgt: lists of ``N`` image arrays (any size; RGB uint8 for synthetic pairs).
        H_gt: ``(N, 3, 3)`` float64 ground-truth ``tgt_H_src`` in the images' own pixels.
        names: one label per pair, for messages.
        info: how the set was made (JSON-able), reported as is.
        points: None (the error is the corners' :func:`ihn_cli.evaluate.metrics.corner_errors`), or one
            ``(K, 2)`` array of source pixels per pair, where the error is measured instead
            (:func:`ihn_cli.evaluate.metrics.point_errors`).
    """

    src: list
    tgt: list
    H_gt: np.ndarray
    names: list[str]
    info: dict = field(default_factory=dict)
    points: list | None = None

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
    from .. import data

    if folder is not None:
        images, _ = data.load_folder(folder)
        return images, folder
    example = Path(__file__).resolve().parents[3] / "examples" / "coffee_tgt.jpg"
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
    from .. import data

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


def read_photos(folder: str, upscale: float = 1.0) -> list[np.ndarray]:
    """The readable photos of ``folder`` (RGB uint8, at their own size).

    Raises:
        InputError: none readable, or one too small for full-resolution pairs (48 px a side after ``upscale``).
    """
    from .. import data

    photos = []
    for path in data.list_images(folder):
        try:
            photos.append(data._read_rgb(path))
        except IHNError:
            continue  # an unreadable file: the others still make pairs
    if not photos:
        raise InputError(f"no readable images in '{folder}'")
    small = [p.shape[1::-1] for p in photos if min(p.shape[:2]) * upscale < 48]
    if small:
        raise InputError(f"an image of {small[0][0]}x{small[0][1]} is too small for full-resolution pairs",
                         hint="use photos at least 48 px on each side")
    return photos


def fullres_pair_set(folder: str, n_pairs: int, seed: int, *, upscale: float = 1.0) -> PairSet:
    """The ``fullres`` protocol (:func:`ihn_cli.evaluate.fullres_protocol.fullres_pairs`): ``n_pairs`` pairs from
    the photos of ``folder`` at their own size (enlarged by ``upscale``), seeded.

    Raises:
        InputError: no readable photo in ``folder``, or one too small for the protocol.
    """
    from .fullres_protocol import fullres_pairs

    photos = read_photos(folder, upscale)
    src, tgt, H_gt, names = fullres_pairs(photos, n_pairs, seed, upscale=upscale)
    info = {"protocol": "fullres", "seed": int(seed), "upscale": float(upscale),
            "images": len(photos)}
    return PairSet(src, tgt, H_gt, names, info)


def wide_pair_set(folder: str, n_pairs: int, seed: int) -> PairSet:
    """The ``wide`` protocol (:func:`ihn_cli.evaluate.wide_protocol.wide_pairs`): ``n_pairs`` wide-baseline
    pairs from the photos of ``folder`` at their own size, seeded; the error measured on a grid of
    each pair's overlap (``points``); ``info["views"]``: each pair's name and view parameters.

    Raises:
        InputError: no readable photo in ``folder``, or one too small for the protocol.
    """
    from .wide_protocol import wide_pairs

    photos = read_photos(folder)
    src, tgt, H_gt, names, points, views = wide_pairs(photos, n_pairs, seed)
    info = {"protocol": "wide", "seed": int(seed), "images": len(photos), "error": "overlap grid", "views": views}
    return PairSet(src, tgt, H_gt, names, info, points)


def read_gt_list(list_file) -> PairSet:
    """Real pairs with ground truth from a list file, at the images' full resolution.

    Each line is ``SRC<TAB>TGT<TAB>H_FILE`` (blank lines and ``#`` comments skipped); relative
    paths are relative to the list file's folder. ``H_FILE`` is read by :func:`read_homography`.

    Raises:
        InputError: a missing list, a malformed line, an unreadable image. MatrixError: a bad H_FILE.
    """
    from ..imageio import read_image

    lf = Path(list_file)
    lines = read_text(lf, "ground-truth list").splitlines()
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
