"""The stages one alignment runs, on prepared pairs (:class:`ihn_cli.pair.Pair`), in the working frames:

1. :func:`start`: the feature start (``init``), if any, and the network's first pass, one forward
   for all the pairs (with ``confidence="full"`` the backward direction in the same forward);
2. :func:`more_passes`: passes 2.. on the source re-warped by the estimate so far, each kept
   only where it does not lower the photometric agreement;
3. :func:`finish`: per pair, the refinement (:data:`ihn_cli.pipeline.REFINES`) and the
   confidence score.

:func:`run` chains them. :class:`Network` wraps an engine with the model's frame: resizing to it
and back, the defect checks, composing with a pre-warp.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from . import confidence as conf
from . import geometry as geo
from . import refine as rf
from .errors import EstimateError, IHNError
from .fullres.restart import from_given
from .photometric import ncc
from .pipeline import REFINES, SEARCHING_REFINES, Pipeline
from .result import AlignResult, init_info

__all__ = ["Network", "run", "start", "more_passes", "finish", "PASS_NCC_SIDE"]

PASS_NCC_SIDE = 256  # the NCC that accepts or rejects a further pass is computed at this size


def _resize(rgb: np.ndarray, size: int) -> np.ndarray:
    """Resize ``(h, w, 3)`` to ``(size, size, 3)``: area averaging when shrinking, bilinear otherwise."""
    h, w = rgb.shape[:2]
    interp = cv2.INTER_AREA if (w > size or h > size) else cv2.INTER_LINEAR
    return cv2.resize(rgb, (size, size), interpolation=interp)


class Network:
    """An engine seen from the images: ``S x S`` inputs in, ``tgt_H_src`` between the images out.

    Args:
        engine: an engine (:mod:`ihn_cli.engine`): ``run(src, tgt, iters, scales) -> (H, mask)``.
        name: the model's name, for results and messages.
        image_size: ``S``, the model's square frame.
    """

    def __init__(self, engine, name: str, image_size: int):
        self.engine, self.name, self.size = engine, name, int(image_size)

    def tensor(self, rgb: np.ndarray) -> np.ndarray:
        """``(h, w, 3)`` float32 RGB -> ``(3, S, S)`` float32, the network's input."""
        return np.ascontiguousarray(_resize(rgb, self.size).transpose(2, 0, 1), np.float32)

    def forward(self, src: np.ndarray, tgt: np.ndarray, iters: int, scales: int):
        """``(B, 3, S, S)`` x 2 -> (model-frame H ``(B, 3, 3)`` float64, mask ``(B, h, w)`` or None)."""
        return self.engine.run(src, tgt, iters, scales)

    def result(self, H_model, mask, src_wh, tgt_wh, iters, scales) -> AlignResult:
        """The network's model-frame answer as an :class:`AlignResult` between images of sizes
        ``src_wh`` and ``tgt_wh``; EstimateError where it is degenerate or not finite."""
        S, e = self.size, self.engine
        H_model = np.asarray(H_model, np.float64)
        # Checked in the model's frame, where both images are S x S: the network's own answer.
        defect = geo.homography_defect(H_model, (S, S))
        if defect is not None:
            raise EstimateError(f"the network's estimate {geo.DEFECTS[defect]}", hint=f"model '{self.name}'")
        H = geo.model_to_image_H(H_model, src_wh, tgt_wh, (S, S))
        if not np.all(np.isfinite(H)):
            raise EstimateError(f"the network's estimate {geo.DEFECTS['non-finite']}", hint=f"model '{self.name}'")
        if mask is not None:
            m = cv2.resize(np.ascontiguousarray(mask, np.float32), tuple(src_wh), interpolation=cv2.INTER_LINEAR)
            mask = np.clip(m, 0.0, 1.0).astype(np.float32)
        return AlignResult(tgt_H_src=H, src_wh=tuple(src_wh), tgt_wh=tuple(tgt_wh), model=self.name, iters=iters,
                           scales=scales, elapsed_ms=0.0, mask=mask, device=e.device, precision=e.precision,
                           precision_reason=e.precision_reason, engine=e.name)

    def coarse(self, H_model, mask, pre, src_wh, tgt_wh, iters, scales) -> AlignResult:
        """The network's answer for one direction, composed with the pre-warp ``pre`` (or None)."""
        if pre is None:
            return self.result(H_model, mask, src_wh, tgt_wh, iters, scales)
        # The network aligned the pre-warped source, which lives in the target's frame.
        res = self.result(H_model, mask, tgt_wh, tgt_wh, iters, scales)
        H = geo.compose(res.tgt_H_src, pre)
        if not geo.is_proper(H, src_wh):
            raise EstimateError("the estimate is degenerate after composing with the feature-based start",
                                hint=f"model '{self.name}'")
        if res.mask is not None:  # back from the pre-warped frame to the source's: m(p) = m'(pre p)
            res.mask = cv2.warpPerspective(res.mask, pre, tuple(src_wh), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                           borderMode=cv2.BORDER_REPLICATE)
        res.tgt_H_src, res.src_wh = H, tuple(src_wh)
        return res

    def passes_from(self, p, starts: list, tgt_tensor: np.ndarray, iters, scales) -> list:
        """One network pass on ``p``'s source pre-warped by each ``tgt_H_src`` of ``starts``, composed
        with it, all in one forward: starts the refinement may try. None where an answer is degenerate."""
        if not starts:
            return []
        srcs = np.stack([self.tensor(rf.prewarp(p.src, H, p.tgt_wh)) for H in starts])
        H_model, _ = self.forward(srcs, np.repeat(tgt_tensor[None], len(starts), axis=0), iters, scales)
        out = []
        for Hm, pre in zip(H_model, starts):
            try:
                out.append(self.coarse(Hm, None, pre, p.src_wh, p.tgt_wh, iters, scales).tgt_H_src)
            except IHNError:
                out.append(None)
        return out


def _feature_start(p, mode: str):
    """The pre-warp for ``init=mode`` (``features`` or ``auto``): (``tgt_H_src`` or None, ``init`` record)."""
    est = rf.feature_init(p.src_gray, p.tgt_gray)
    # Motion in px of a 128 x 128 frame whatever the model's size (the training range is 32 of 128).
    return rf.choose_init(est, mode, p.src_wh, p.tgt_wh, 128)


def start(net: Network, pairs: list, pipe: Pipeline, iters: int, scales: int, fail) -> tuple[dict, dict]:
    """The feature start and the first pass for every pair, one forward. Sets ``p.result`` (or
    calls ``fail(index, error)``). Returns ``(target tensors by index, backward answers by index)``;
    the backward answers (``src_H_tgt``, None where unusable) only with ``confidence="full"``."""
    full = pipe.confidence == "full"
    srcs, tgts, tgt_tensors = [], [], {}
    for p in pairs:
        t0 = time.perf_counter()
        p.pre, p.init = (None, init_info("identity")) if pipe.init == "identity" else _feature_start(p, pipe.init)
        srcs.append(net.tensor(p.src if p.pre is None else rf.prewarp(p.src, p.pre, p.tgt_wh)))
        tgt_tensors[p.index] = net.tensor(p.tgt)
        tgts.append(tgt_tensors[p.index])
        if full:  # the backward direction, in the same forward
            srcs.append(net.tensor(p.tgt if p.pre is None else rf.prewarp(p.tgt, geo.invert(p.pre), p.src_wh)))
            tgts.append(net.tensor(p.src))
        p.own_s += time.perf_counter() - t0
    H, mask = net.forward(np.stack(srcs), np.stack(tgts), iters, scales)
    step = 2 if full else 1
    backward = {}
    for k, p in enumerate(pairs):
        j = k * step
        try:
            p.result = net.coarse(H[j], None if mask is None else mask[j], p.pre, p.src_wh, p.tgt_wh, iters, scales)
        except IHNError as e:
            usable_pre = p.pre is not None and geo.is_proper(p.pre, p.src_wh)
            if not usable_pre and pipe.refine not in SEARCHING_REFINES:
                fail(p.index, e)
                continue
            # The network's answer is unusable: the feature start stands where there is one, with no
            # network pass kept (passes 0), and the refinement starts from it. Without one, the
            # refinement's other candidates may still answer; the start is the network's frame
            # change alone, and the pair fails where the answer is still that (see `run`).
            p.result = net.result(np.eye(3), None, p.src_wh, p.tgt_wh, iters, scales)
            p.result.passes = 0
            if usable_pre:
                p.result.tgt_H_src = geo.normalize(p.pre)
            else:
                p.network_error = e
        if full:
            try:
                pre_back = None if p.pre is None else geo.invert(p.pre)
                backward[p.index] = net.coarse(H[j + 1], None, pre_back, p.tgt_wh, p.src_wh, iters, scales).tgt_H_src
            except IHNError:
                backward[p.index] = None  # an unusable backward estimate: the forward one is not trusted (score 0)
    return tgt_tensors, backward


def more_passes(net: Network, pairs: list, tgt_tensors: dict, passes: int, iters: int, scales: int) -> None:
    """Passes 2..``passes``: the network again on the source re-warped by the current estimate,
    composed with it. A pass is kept only where it does not lower the photometric agreement
    (NCC on the overlap): repeated passes converge on most pairs but can run away on a few."""
    live = [p for p in pairs if p.result is not None]
    score = {p.index: ncc(p.src_gray, p.tgt_gray, p.result.tgt_H_src, max_side=PASS_NCC_SIDE)[0] for p in live}
    for _ in range(passes - 1):
        if not live:
            return
        srcs = [net.tensor(rf.prewarp(p.src, p.result.tgt_H_src, p.tgt_wh)) for p in live]
        tgts = [tgt_tensors[p.index] for p in live]  # the targets do not change between passes
        H, mask = net.forward(np.stack(srcs), np.stack(tgts), iters, scales)
        kept = []
        for k, p in enumerate(live):
            try:
                cand = net.coarse(H[k], None if mask is None else mask[k], p.result.tgt_H_src, p.src_wh, p.tgt_wh,
                                  iters, scales)
            except IHNError:
                continue  # a degenerate pass: keep the previous estimate, stop this pair
            value = ncc(p.src_gray, p.tgt_gray, cand.tgt_H_src, max_side=PASS_NCC_SIDE)[0]
            if value >= score[p.index]:
                cand.passes = p.result.passes + 1
                p.result, score[p.index] = cand, value
                kept.append(p)
        live = kept


def finish(net: Network, p, pipe: Pipeline, tgt_tensor: np.ndarray, back, iters: int, scales: int) -> AlignResult:
    """One pair's refinement and confidence on its network answer ``p.result``; the result."""
    t0 = time.perf_counter()
    res = p.result
    res.init = p.init
    refiner = REFINES[pipe.refine]
    if refiner is not None:
        r = refiner(p.src_gray, p.tgt_gray, res.tgt_H_src, src_mask=res.mask,  # -mov: moving objects ignored
                    network=lambda Hs: net.passes_from(p, Hs, tgt_tensor, iters, scales))
        res.tgt_H_src, res.refined, res.refine_status, res.refine_detail = r.tgt_H_src, r.refined, r.status, r.detail
        res.refine_start = getattr(r, "start", "given")
        stats = getattr(r, "stats", None)  # the full-resolution stage's evidence
        res.refine_stats = stats() if stats is not None else None
    if pipe.confidence != "none":
        evidence = None if res.refine_stats is None else {"status": res.refine_status, **res.refine_stats}
        res.confidence = conf.assess(p.src_gray, p.tgt_gray, res.tgt_H_src, pipe.confidence, src_H_tgt=back,
                                     refine=evidence)
    p.own_s += time.perf_counter() - t0
    return res


def run(net: Network, pairs: list, pipe: Pipeline, iters: int, scales: int, fail) -> dict:
    """Align prepared pairs with the steps of ``pipe`` (one network forward per pass for all).

    Returns ``{pair.index: AlignResult}`` in the images' own frames (:meth:`ihn_cli.pair.Pair.to_full`),
    each with its ``elapsed_ms``: its own stages' time plus an even share of the forwards'. A
    pair's IHNError goes to ``fail(index, error)`` instead.
    """
    t0 = time.perf_counter()
    tgt_tensors, backward = start(net, pairs, pipe, iters, scales, fail)
    if pipe.passes > 1:
        more_passes(net, pairs, tgt_tensors, pipe.passes, iters, scales)
    shared_s = time.perf_counter() - t0 - sum(p.own_s for p in pairs)
    done = {}
    for p in pairs:
        if p.result is None:
            continue
        res = finish(net, p, pipe, tgt_tensors[p.index], backward.get(p.index), iters, scales)
        if p.network_error is not None and from_given(res.refine_start):
            fail(p.index, p.network_error)  # no candidate but the network's own, unusable answer
            continue
        res = p.to_full(res)
        res.elapsed_ms = (p.own_s + shared_s / len(pairs)) * 1000.0
        done[p.index] = res
    return done
