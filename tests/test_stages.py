"""The stages around the network (ihn_cli.stages) with stand-in engines: an unusable network answer
after a feature start falls back to that start instead of an error."""

from __future__ import annotations

import numpy as np
import pytest

from ihn_cli import geometry as geo
from ihn_cli import stages
from ihn_cli.errors import EstimateError
from ihn_cli.pair import load_image, prepare_pair
from ihn_cli.pipeline import Pipeline

from test_refine import pair_with

W, H = 320, 240
# 80 px of 320 (32 px of the 128 frame): beyond init=auto's threshold, so the feature start is used.
H_TRUE = geo.compose(np.array([[1.0, 0, 80.0], [0, 1, 12.0], [0, 0, 1]]),
                     geo.disp_to_H(np.array([[3.0, -2.0], [-4.0, 1.0], [2.0, 5.0], [-1.0, -3.0]]), H, W))


class Engine:
    """An engine that answers ``answer`` (model frame) for every pair."""

    name, device, precision, precision_reason = "stand-in", "cpu", "fp32", "a test"

    def __init__(self, answer):
        self.answer = np.asarray(answer, np.float64)

    def run(self, src, tgt, iters, scales):
        return np.repeat(self.answer[None], len(src), axis=0), None


# Proper on the 128 x 128 frame (its horizon x = 140 lies just right of it), but composed with a
# feature start that moves the source's right edge past x = 140 it is degenerate.
FOLD = np.array([[1.0, 0, 0], [0, 1, 0], [-1 / 140, 0, 1.0]])


def _align(answer, init, refine="none"):
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    errors = []
    pair = prepare_pair(0, load_image(src, None), load_image(tgt, None))
    done = stages.run(stages.Network(Engine(answer), "stand-in", 128), [pair],
                      Pipeline(init=init, passes=2, refine=refine, confidence="fast"), 1, 1,
                      lambda i, e: errors.append(e))
    return done.get(0), errors


@pytest.mark.parametrize("answer", [FOLD, np.full((3, 3), np.nan)], ids=["degenerate-composed", "non-finite"])
def test_an_unusable_network_answer_after_a_feature_start_gives_the_feature_start(answer):
    assert geo.is_proper(FOLD, (128, 128))
    res, errors = _align(answer, "auto")
    assert not errors and res is not None
    assert res.init["used"] == "features" and res.passes == 0
    assert geo.corner_error(res.tgt_H_src, H_TRUE, H, W) < 1.0  # SIFT's answer
    refined, errors = _align(answer, "auto", refine="fullres")
    assert not errors and geo.corner_error(refined.tgt_H_src, H_TRUE, H, W) < 0.1, refined.refine_detail


def test_without_a_feature_start_an_unusable_answer_is_still_an_error():
    res, errors = _align(np.full((3, 3), np.nan), "identity")
    assert res is None and len(errors) == 1 and isinstance(errors[0], EstimateError)
