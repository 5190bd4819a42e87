"""Helpers shared by the CLI tests: tiny random-init weights, tiny images, a CliRunner call."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from ihn_cli.cli import main

W, H = 64, 48  # test image size

#: The validation photos: ``IHN_VAL_PHOTOS``, else ``../shared/photos/val`` beside the repository (as CI has them).
VAL = Path(os.environ.get("IHN_VAL_PHOTOS") or Path(__file__).resolve().parents[2] / "shared" / "photos" / "val")


def val_photo(name: str) -> Path:
    """The validation photo ``name``; the calling test is skipped where it is missing."""
    path = VAL / name
    if not path.is_file():
        pytest.skip(f"no validation photo {path} (CI has them at ../shared/photos/val)")
    return path

# The corner pixel centres of a W x H source, TL, TR, BR, BL, as cv2.perspectiveTransform wants them.
CORNERS = np.array([[[0, 0], [W - 1, 0], [W - 1, H - 1], [0, H - 1]]], dtype=np.float64)


def tiny_config(preset: str) -> dict:
    """A preset's config shrunk so that a forward pass takes milliseconds (same architecture)."""
    from ihn_cli.model import PRESETS

    return dict(PRESETS[preset], dim=32, n1=16, n2=16, radius=2, iters=2, image_size=64)


def make_weights(path, preset: str = "ihn-1s", name: str = "tiny-1s", seed: int = 0) -> str:
    """Save a random-init tiny model of ``preset``'s kind as a weights file; returns its sha256."""
    import torch

    from ihn_cli.model import build_model
    from ihn_cli.weights import save_weights

    config = tiny_config(preset)
    torch.manual_seed(seed)
    return save_weights(path, build_model(config), config, name)


def textured(seed: int = 0, w: int = W, h: int = H) -> np.ndarray:
    """A ``(h, w, 3)`` uint8 RGB image of smooth random texture."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return cv2.GaussianBlur(img, (0, 0), 1.5)


def make_pair(folder) -> tuple[str, str]:
    """Write ``a.png`` (source) and ``b.png`` (the source shifted by 3 px) in ``folder``; their paths."""
    src = textured()
    a, b = str(folder / "a.png"), str(folder / "b.png")
    cv2.imwrite(a, src[:, :, ::-1])
    cv2.imwrite(b, np.roll(src, 3, axis=1)[:, :, ::-1])
    return a, b


def read_rgb(path) -> np.ndarray:
    """An image file as RGB (or gray) uint8, through OpenCV (independent of the code under test)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, f"cannot read {path}"
    return img[:, :, ::-1] if img.ndim == 3 else img


def ihn(args, input=None, env=None):
    """Run ``ihn ARGS`` in-process; stdout and stderr stay separate (click >= 8.2)."""
    return CliRunner().invoke(main, [str(a) for a in args], input=input, env=env)


def status_line(stdout: str, what: str = "answers") -> str:
    """The summary line ``ihn align --batch`` prints on stderr for the records in ``stdout``
    ("" when every answer is ok): random-init weights often give doubtful answers."""
    import json

    from ihn_cli.cli._outputs import status_summary

    recs = [json.loads(line) for line in stdout.splitlines()]
    answers = [r for r in recs if "error" not in r]
    counts = {}
    for r in answers:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    line = status_summary(counts, len(answers), what)
    return "" if line is None else line + "\n"
