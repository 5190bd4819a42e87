"""The shipped weights against what the README says of them: the example pair, and accuracy on
photos no model was trained on (``../shared/photos/val`` next to the repository, where CI has it;
``IHN_VAL_PHOTOS`` names another folder)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cli_support import VAL

from ihn_cli import Aligner
from ihn_cli import evaluate as E
from ihn_cli import geometry as geo
from ihn_cli.imageio import read_image
from ihn_cli.pipeline import NETWORK

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


@pytest.fixture(scope="module")
def ihn_1s():
    return Aligner.from_pretrained("ihn-1s", device="cpu", precision="fp32")


def test_example_pair_is_aligned_to_its_ground_truth(ihn_1s):
    gt = json.loads((EXAMPLES / "coffee_gt.json").read_text())
    H_gt = np.array(gt["homography"])
    src, tgt = read_image(EXAMPLES / "coffee_src.jpg"), read_image(EXAMPLES / "coffee_tgt.jpg")
    w, h = gt["source_size"]
    res = ihn_1s.align(src, tgt)  # the default pipeline, as `ihn align`
    assert res.refine_status == "ok" and res.confidence.score > 0.9
    assert geo.corner_error(res.tgt_H_src, H_gt, h, w) < 0.15  # px; the corners move by up to 34 px
    # On a pair this small and clean ECC is the more precise refinement.
    ecc = ihn_1s.align(src, tgt, refine="ecc")
    assert ecc.refine_status == "ok" and geo.corner_error(ecc.tgt_H_src, H_gt, h, w) < 0.05
    alone = ihn_1s.align(src, tgt, **NETWORK.as_dict())
    assert geo.corner_error(alone.tgt_H_src, H_gt, h, w) < 1.0


@pytest.mark.slow
@pytest.mark.skipif(not VAL.is_dir(), reason=f"no validation photos at {VAL} (CI has them at ../shared/photos/val)")
def test_shipped_ihn_1s_meets_the_readme_accuracy_on_val_pairs(ihn_1s):
    # The README's pairs (10 per photo, seed 1234), every 6th: 40 pairs. On all 240 the README
    # gives the network alone a median of 0.29 px and 96.7 % under 1 px.
    images, _ = load_val()
    pairs = E.synthetic_pairs(images, 10, 1234)
    keep = list(range(0, len(pairs), 6))
    subset = E.PairSet([pairs.src[i] for i in keep], [pairs.tgt[i] for i in keep], pairs.H_gt[keep],
                       [pairs.names[i] for i in keep])
    method = E.Method("ihn-1s", "ihn-1s", aligner=ihn_1s, pipeline=NETWORK)
    res = E.evaluate_methods([method], subset, batch_size=8)[0]
    assert res["n"] == 40 and res["failures"] == 0
    assert res["median"] < 0.32 and res["under_1px"] >= 0.95 and res["p90"] < 0.7


def load_val():
    from ihn_cli.data import load_folder

    images, names = load_folder(str(VAL))
    assert len(images) == 24, f"{VAL} holds {len(images)} photos, the README's set has 24"
    return images, names
