"""Synthetic training and evaluation pairs (the paper's MSCOCO protocol), generated on the fly.

An image is resized to 320x240; a ``size x size`` crop at a random position is the *target*;
its four corners, each moved uniformly by up to ``rho`` px, bound the region that is warped
back onto a ``size x size`` square: the *source*. The ground truth is the corner displacement
``disp`` (TL, TR, BR, BL), so ``tgt_H_src = disp_to_H(disp)``: source corner ``c`` shows the scene
point at target pixel ``c + disp``.

Every pair is a pure function of ``(seed, index)``, so a training run resumes exactly and an
evaluation set is the same on every machine.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger("ihn_cli")

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".webp", ".bmp")
BASE_WH = (320, 240)


@dataclass
class PairOptions:
    """How pairs are made. ``photometric``: independent brightness/contrast/gamma/colour changes on the
    two sides; ``blur`` / ``noise``: probability of a Gaussian blur / noise on each side;
    ``moving_objects``: paste 1-3 patches of other images onto the source (breaks the homography locally)."""

    size: int = 128
    rho: float = 32.0
    photometric: bool = False
    blur: float = 0.0
    noise: float = 0.0
    moving_objects: bool = False


def list_images(folder: str) -> list[str]:
    """Image files directly in ``folder`` (sorted, so a seed means the same thing everywhere)."""
    if not os.path.isdir(folder):
        from .errors import InputError

        raise InputError(f"not a directory: '{folder}'")
    return sorted(
        os.path.join(folder, f) for f in os.listdir(folder) if f.lower().endswith(IMAGE_EXTS) and not f.startswith(".")
    )


def _read_rgb(path: str) -> np.ndarray:
    from .imageio import read_image, to_uint8_rgb

    return to_uint8_rgb(read_image(path))


def load_folder(folder: str, wh=BASE_WH) -> tuple[list[np.ndarray], list[str]]:
    """Read every image of ``folder`` resized to ``wh`` (RGB uint8). Unreadable files are skipped with one
    warning each. Returns (images, names)."""
    images, names, skipped = [], [], 0
    for path in list_images(folder):
        try:
            img = _read_rgb(path)
        except Exception as exc:  # any unreadable file: skip it, the run goes on
            log.warning("skipping %s: %s", path, exc)
            skipped += 1
            continue
        images.append(cv2.resize(img, wh, interpolation=cv2.INTER_AREA))
        names.append(os.path.basename(path))
    if skipped:
        log.warning("%d unreadable file(s) skipped in %s", skipped, folder)
    if not images:
        from .errors import InputError

        raise InputError(f"no readable images in '{folder}'")
    return images, names


def load_paired_folders(dir_a: str, dir_b: str, wh=BASE_WH):
    """Pixel-aligned pairs of two modalities with the same file names: (images_a, images_b, names)."""
    a, names_a = load_folder(dir_a, wh)
    b, names_b = load_folder(dir_b, wh)
    index_b = {n: i for i, n in enumerate(names_b)}
    common = [n for n in names_a if n in index_b]
    if not common:
        from .errors import InputError

        raise InputError(f"no file names in common between '{dir_a}' and '{dir_b}'")
    ia = {n: i for i, n in enumerate(names_a)}
    return [a[ia[n]] for n in common], [b[index_b[n]] for n in common], common


def _photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = img.astype(np.float32) / 255.0
    x = x ** rng.uniform(0.7, 1.4)  # gamma
    x = x * rng.uniform(0.6, 1.4) + rng.uniform(-0.15, 0.15)  # contrast, brightness
    x = x * rng.uniform(0.8, 1.2, size=3)  # colour cast (white balance, season)
    return np.clip(x * 255.0, 0, 255).astype(np.uint8)


def _degrade(img: np.ndarray, rng: np.random.Generator, opts: PairOptions) -> np.ndarray:
    if opts.blur and rng.random() < opts.blur:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.5))
    if opts.noise and rng.random() < opts.noise:
        n = rng.normal(0, rng.uniform(2, 8), img.shape)
        img = np.clip(img.astype(np.float32) + n, 0, 255).astype(np.uint8)
    return img


def _paste_objects(img: np.ndarray, donor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Paste 1-3 elliptical patches of ``donor`` at random places: objects that move independently."""
    out = img.copy()
    s = img.shape[0]
    for _ in range(rng.integers(1, 4)):
        ph, pw = rng.integers(s // 8, s // 3, size=2)
        y, x = rng.integers(0, s - ph), rng.integers(0, s - pw)
        dy, dx = rng.integers(0, donor.shape[0] - ph), rng.integers(0, donor.shape[1] - pw)
        mask = np.zeros((ph, pw), np.uint8)
        cv2.ellipse(mask, (pw // 2, ph // 2), (pw // 2, ph // 2), 0, 0, 360, 1, -1)
        region = out[y : y + ph, x : x + pw]
        patch = donor[dy : dy + ph, dx : dx + pw]
        region[mask > 0] = patch[mask > 0]
    return out


def make_pair(img: np.ndarray, rng: np.random.Generator, opts: PairOptions, img_b: np.ndarray | None = None,
              donor: np.ndarray | None = None):
    """One pair from one 320x240 image (or two pixel-aligned images ``img`` / ``img_b`` of two modalities:
    the source is cut from ``img``, the target from ``img_b``).

    Returns ``(src, tgt, disp)``: two ``(size, size, 3)`` uint8 images and the ``(4, 2)`` float32 ground
    truth, the source corners' displacement into the target (TL, TR, BR, BL).
    """
    s, rho = opts.size, opts.rho
    H, W = img.shape[:2]
    margin = int(np.ceil(rho))
    if W < s + 2 * margin or H < s + 2 * margin:
        raise ValueError(f"image {W}x{H} too small for crops of {s} with rho {rho}")
    x0 = rng.integers(margin, W - s - margin + 1)
    y0 = rng.integers(margin, H - s - margin + 1)
    corners = np.array([[0, 0], [s - 1, 0], [s - 1, s - 1], [0, s - 1]], np.float32)
    disp = rng.uniform(-rho, rho, size=(4, 2)).astype(np.float32)
    # img -> source: the perturbed quadrilateral (in img pixels) maps onto the square.
    quad = corners + disp + np.array([x0, y0], np.float32)
    src_M_img = cv2.getPerspectiveTransform(quad, corners)
    src = cv2.warpPerspective(img, src_M_img, (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    tgt_img = img if img_b is None else img_b
    tgt = tgt_img[y0 : y0 + s, x0 : x0 + s].copy()
    if opts.moving_objects and donor is not None:
        src = _paste_objects(src, cv2.resize(donor, (W, H)), rng)
    if opts.photometric:
        src, tgt = _photometric(src, rng), _photometric(tgt, rng)
    src, tgt = _degrade(src, rng, opts), _degrade(tgt, rng, opts)
    return src, tgt, disp


def _to_nchw(images) -> np.ndarray:
    """``n`` x ``(S, S, 3)`` uint8 -> ``(n, 3, S, S)`` float32 in [0, 1], the network's input."""
    return np.stack(images).transpose(0, 3, 1, 2).astype(np.float32) / 255.0


class PairSource:
    """Deterministic pairs from a set of 320x240 images: ``batch(seed, index, n)`` is the same on every call."""

    def __init__(self, images: list[np.ndarray], opts: PairOptions, images_b: list[np.ndarray] | None = None):
        self.images, self.images_b, self.opts = images, images_b, opts

    def pair(self, seed: int, index: int):
        rng = np.random.default_rng([seed, index])
        i = int(rng.integers(len(self.images)))
        donor = self.images[int(rng.integers(len(self.images)))] if self.opts.moving_objects else None
        b = None if self.images_b is None else self.images_b[i]
        return make_pair(self.images[i], rng, self.opts, img_b=b, donor=donor)

    def batch(self, seed: int, start: int, n: int):
        """Pairs ``start .. start+n-1``: ``(src (n,3,S,S) float32 [0,1], tgt, disp (n,4,2))`` as numpy."""
        srcs, tgts, disps = zip(*(self.pair(seed, start + k) for k in range(n)))
        return _to_nchw(srcs), _to_nchw(tgts), np.stack(disps)


def eval_pairs(images: list[np.ndarray], per_image: int, seed: int, opts: PairOptions | None = None):
    """A fixed evaluation set: ``per_image`` pairs from each image, in order (``(src, tgt, disp)`` arrays)."""
    opts = opts or PairOptions()
    srcs, tgts, disps = [], [], []
    for i, img in enumerate(images):
        for k in range(per_image):
            rng = np.random.default_rng([seed, i, k])
            # Moving objects come from another image of the set, never the pair's own.
            donor = images[(i + 1 + k) % len(images)] if opts.moving_objects and len(images) > 1 else None
            s, t, d = make_pair(img, rng, opts, donor=donor)
            srcs.append(s), tgts.append(t), disps.append(d)
    return _to_nchw(srcs), _to_nchw(tgts), np.stack(disps)
