"""Align a sequence of frames (a folder of images or a video) to one reference frame.

Consecutive frames are aligned pairwise (frame ``k`` as the source, the previous processed frame
as the target: ``prev_H_k`` maps a pixel of frame ``k`` to the previous frame's pixel), and the
links are chained to the reference frame (:func:`chain_to_reference`):

* reference ``first``: ``ref_H_k = ref_H_{k-1} @ prev_H_k``;
* reference ``middle``: the same after the middle frame, and ``ref_H_k = ref_H_{k+1} @ inv(prev_H_{k+1})``
  before it.

Chained links add their errors up (drift). With ``anchor="keyframes"`` (the default) the chain
only predicts: each frame is then refined directly against the reference frame, starting from
the prediction, where the two overlap enough (:data:`MIN_ANCHOR_OVERLAP` of the anchor's area,
the frame placed by the prediction), so that ``ref_H_k`` carries the error of one refinement,
not of ``k`` links. With reference ``first``, a frame that overlaps the reference too little is
refined against the latest *key frame* instead (a frame already placed; ``ref_H_k =
ref_H_key @ key_H_k``); a frame becomes the key frame once it overlaps the previous key frame (or
the reference) less than :data:`KEYFRAME_OVERLAP`.

The anchoring refinement is the links' own kind (:data:`ANCHOR_REFINES`): with ``fullres`` (the
default pipeline's) :func:`ihn_cli.fullres.refine_fullres`, whose robust fit leaves out the cells
on moving objects; with ``ecc``, ECC at the frames' own resolution, one level (capped as in
:mod:`ihn_cli.refine`; with an -mov model, the link's mask of moving objects in the frame). It
may move a corner at most :data:`ANCHOR_MAX_SHIFT_MODEL_PX` from the prediction. When no anchor
overlaps enough, or the refinement fails, diverges or lowers the photometric agreement by more
than :data:`ANCHOR_NCC_TOLERANCE`, the frame keeps the chain's prediction. Each record says which
(``anchor``: ``reference``, ``keyframe`` or ``chain``). Anchoring needs a refinement, so with
``refine="none"`` (or ``anchor="chain"``) every frame is chained.

Each processed frame gives one record (a JSON-able dict, see :func:`run_sequence`); with a
stabilised-output folder, each frame is also warped into the reference frame's pixels
(``ref_H_k``, at the reference frame's size) and written there as ``NNNNNN.png`` (the frame's index),
atomically. With reference ``first`` the records stream out as the frames are aligned; with
``middle`` they come once every link is known (the frames are then read a second time for the
stabilised output).

A link whose estimate fails (a non-finite or degenerate network answer) is reported in its
frame's record (``error``) and taken as the identity, so that the chain goes on.

With ``max_side``, frames with a longer side are aligned and anchored on working copies of that
long side (:func:`read_frames`); the records and the stabilised frames are converted to the
frames' own pixels.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import numpy as np

from . import geometry as geo
from .anchors import (ANCHOR_MAX_SHIFT_MODEL_PX, ANCHOR_NCC_TOLERANCE, ANCHOR_REFINES, KEYFRAME_OVERLAP,
                      MIN_ANCHOR_OVERLAP, Anchors, overlap)
from .errors import IHNError, InputError, OutputError
from .frames import VIDEO_EXTS, Frame, check_every, check_sequence, read_frames

__all__ = ["VIDEO_EXTS", "REFERENCES", "ANCHORS", "ANCHOR_REFINES", "MIN_ANCHOR_OVERLAP", "KEYFRAME_OVERLAP", "ANCHOR_MAX_SHIFT_MODEL_PX",
           "ANCHOR_NCC_TOLERANCE", "Frame", "check_sequence", "read_frames", "chain_to_reference", "overlap", "Anchors",
           "prepare_output_dir", "run_sequence"]

REFERENCES = ("first", "middle")
#: ``keyframes``: refine each frame against the reference (or a key frame) where they overlap;
#: ``chain``: the product of the links only.
ANCHORS = ("keyframes", "chain")


def chain_to_reference(prev_H: list, ref: int) -> list[np.ndarray]:
    """Compose consecutive links into homographies to the reference.

    Args:
        prev_H: ``n`` entries; ``prev_H[k]`` (``(3, 3)``, ``k >= 1``) maps processed frame ``k``'s
            pixels to frame ``k - 1``'s; ``prev_H[0]`` is ignored.
        ref: the reference's position in ``0 .. n-1``.
    Returns:
        ``ref_H_k`` for every ``k`` (``(3, 3)`` float64, normalised; the identity at ``ref``).
    """
    n = len(prev_H)
    if not 0 <= ref < n:
        raise ValueError(f"reference {ref} outside 0..{n - 1}")
    out: list = [None] * n
    out[ref] = np.eye(3)
    for k in range(ref + 1, n):
        out[k] = geo.compose(out[k - 1], prev_H[k])
    for k in range(ref - 1, -1, -1):
        out[k] = geo.compose(out[k + 1], geo.invert(prev_H[k + 1]))
    return out


def prepare_output_dir(folder) -> Path:
    """Make sure the stabilised-output folder exists (created if missing; its parent must exist).

    Raises OutputError when it cannot be used."""
    d = Path(os.fspath(folder))
    if d.exists() and not d.is_dir():
        raise OutputError(f"cannot write to '{d}': it is not a directory")
    if not d.exists():
        if not d.parent.is_dir():
            raise OutputError(f"cannot create '{d}': directory '{d.parent}' does not exist")
        try:
            d.mkdir()
        except OSError as e:
            raise OutputError(f"cannot create '{d}': {e.strerror or e}") from None
    return d


def _stabilize(frame: Frame, ref_H: np.ndarray, ref_wh, folder: Path) -> str:
    """``frame`` as read warped by ``ref_H`` (between the frames as read) into ``ref_wh``, written."""
    from .imageio import write_image
    from .render import warp_image

    path = folder / f"{frame.index:06d}.png"
    write_image(path, warp_image(frame.as_read, ref_H, ref_wh))
    return str(path)


def _as_read(a_H_k, k: Frame, a: Frame) -> np.ndarray:
    """``a_H_k`` between the working copies of frames ``k`` and ``a`` -> between the frames as read."""
    if k.full is None and a.full is None:
        return a_H_k
    return geo.normalize(geo.resize_H(a_H_k, k.wh, k.full_wh, a.wh, a.full_wh))


_NO_ANCHOR = {"anchor": None, "anchor_frame": None, "anchor_status": None}  # the reference frame
_CHAINED = {"anchor": "chain", "anchor_frame": None, "anchor_status": "off"}  # anchoring not asked for


def _record(frame: Frame, ref_index: int, prev_index, ref_H, prev_H, result, error, anchor: dict,
            engine: str) -> dict:
    w, h = frame.full_wh
    rec = {
        "frame": frame.index,
        "file": frame.file,
        "time_s": frame.time_s,
        "size": [int(w), int(h)],
        "reference": ref_index,
        "previous": prev_index,
        "H_to_reference": np.asarray(ref_H, np.float64).tolist(),
        "H_to_previous": None if prev_H is None else np.asarray(prev_H, np.float64).tolist(),
        **anchor,
        "confidence": None,
        "status": None,
        "refined": None,
        "refine_status": None,
        "elapsed_ms": None,
        "engine": engine,
        "stabilized": None,
    }
    if result is not None:
        from .result import answer_fields

        rec.update(answer_fields(result, ("confidence", "status", "refined", "refine_status", "elapsed_ms")))
    if error is not None:
        rec["error"] = error
    return rec


def run_sequence(aligner, path, *, reference: str = "first", every: int = 1, stabilized=None,
                 batch_size: int = 8, anchor: str = "keyframes", max_side: int | None = None,
                 **align_kw) -> Iterator[dict]:
    """Align the frames of ``path`` to the reference frame; yield one record per processed frame.

    Args:
        aligner: an :class:`ihn_cli.api.Aligner`.
        path: a folder of images or a video file (see :func:`read_frames`).
        reference: ``first`` or ``middle`` (the middle one of the processed frames).
        every: process every N-th frame only.
        stabilized: a folder for the stabilised frames (see :func:`prepare_output_dir`), or None.
        batch_size: consecutive pairs sent through the network at once.
        anchor: ``keyframes`` (refine each frame against the reference or a key frame where they
            overlap, see the module's docstring; key frames with reference ``first`` only) or
            ``chain`` (the links' product only).
        max_side: frames with a longer side are aligned on working copies of this long side
            (:func:`read_frames`); the records and the stabilised frames are in the frames' own
            pixels. None: the aligner's pipeline's (``Pipeline.max_side``).
        align_kw: ``iters``, ``scales``, ``init``, ``refine``, ``confidence`` for ``align_batch``.
    Yields:
        ``{"frame", "file", "time_s", "size", "reference", "previous", "H_to_reference",
        "H_to_previous", "anchor", "anchor_frame", "anchor_status", "confidence", "status", "refined",
        "refine_status", "elapsed_ms", "engine", "stabilized"}`` (plus ``"error"`` for a failed link),
        in frame order. ``engine`` is what runs the network (``torch`` or ``onnx``, every frame's). The reference frame's ``H_to_reference`` is the identity; the first frame has
        no previous one (null fields). ``confidence``, ``refined`` and ``refine_status`` are the
        link's; ``anchor`` says how ``H_to_reference`` was found (null for the reference frame).
    """
    if reference not in REFERENCES:
        raise InputError(f"unknown reference {reference!r}", hint="use first or middle")
    if anchor not in ANCHORS:
        raise InputError(f"unknown anchor {anchor!r}", hint="use " + ", ".join(ANCHORS))
    # The refinement the links get: the one asked for, else the aligner's own.
    refine = align_kw.get("refine") or getattr(getattr(aligner, "pipeline", None), "refine", "none")
    # The anchoring refinement: the links' own where it is one of ANCHOR_REFINES (None: chain only).
    anchoring = None
    if anchor == "keyframes" and refine != "none":
        anchoring = refine if refine in ANCHOR_REFINES else ANCHOR_REFINES[0]
    every = check_every(every)
    if max_side is None:
        max_side = getattr(getattr(aligner, "pipeline", None), "max_side", None)
    if max_side is not None:
        align_kw["max_side"] = max_side  # the working copies fit it: the links are between them
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise InputError("batch_size must be >= 1")
    out_dir = None if stabilized is None else prepare_output_dir(stabilized)

    if reference == "first":
        yield from _run_first(aligner, path, every, out_dir, batch_size, align_kw, anchoring, max_side)
        return

    # middle: all the links first (no images kept), then the anchoring (a second reading), then
    # the records, then the stabilised frames.
    links = list(_links(aligner, path, every, batch_size, align_kw, max_side))
    ref = len(links) // 2
    prev_Hs = [ln[2] if ln[2] is not None else np.eye(3) for ln in links]
    chain = chain_to_reference(prev_Hs, ref)
    infos = [dict(_NO_ANCHOR) if k == ref else dict(_CHAINED) for k in range(len(links))]
    if anchoring:
        chain, infos = _anchor_middle(path, every, ref, prev_Hs, chain, anchoring, max_side)
    ref_frame = links[ref][0]
    chain = [_as_read(H, frame, ref_frame) for H, (frame, *_) in zip(chain, links)]
    records = []
    for k, (frame, prev_index, prev_H, result, error) in enumerate(links):
        if prev_H is not None:
            prev_H = _as_read(prev_H, frame, links[k - 1][0])
        records.append(_record(frame, ref_frame.index, prev_index, chain[k], prev_H, result, error, infos[k],
                               aligner.engine.name))
    if out_dir is not None:
        for k, frame in enumerate(read_frames(path, every)):  # as read: the stabilised frames are full size
            records[k]["stabilized"] = _stabilize(frame, chain[k], ref_frame.full_wh, out_dir)
    yield from records


def _anchor_middle(path, every, ref: int, prev_Hs: list, chain: list, refine: str,
                   max_side: int | None) -> tuple[list, list]:
    """Reference ``middle``: each frame refined against the reference from the chain's prediction
    (no key frames); a frame left on the chain is then chained from its neighbour towards the
    reference, anchored or not. Returns ``(ref_H per frame, anchor info per frame)``."""
    reference = next(f for k, f in enumerate(read_frames(path, every, max_side)) if k == ref)
    anchors = Anchors(reference, keyframes=False, refine=refine)
    out, infos = list(chain), [dict(_NO_ANCHOR) for _ in chain]
    for k, frame in enumerate(read_frames(path, every, max_side)):
        if k != ref:
            out[k], infos[k] = anchors.place(frame, chain[k])
    for k in range(ref + 1, len(out)):
        if infos[k]["anchor"] == "chain":
            out[k] = geo.compose(out[k - 1], prev_Hs[k])
    for k in range(ref - 1, -1, -1):
        if infos[k]["anchor"] == "chain":
            out[k] = geo.compose(out[k + 1], geo.invert(prev_Hs[k + 1]))
    return out, infos


def _links(aligner, path, every, batch_size, align_kw, max_side) -> Iterator[tuple]:
    """``(frame, previous index, prev_H or None, AlignResult or None, error or None)`` per frame,
    the frame's pixels replaced by 0-stride arrays of their shapes (to keep memory flat)."""
    for frame, prev_index, prev_H, result, error in _aligned(aligner, path, every, batch_size, align_kw, max_side):
        if result is not None:
            result.mask = None  # a full-size array per frame otherwise (-mov models)
        yield frame.light(), prev_index, prev_H, result, error


def _aligned(aligner, path, every, batch_size, align_kw, max_side) -> Iterator[tuple]:
    """Frames with their link to the previous processed frame, aligned ``batch_size`` pairs at a
    time (between the working copies)."""
    frames = read_frames(path, every, max_side)
    prev = next(frames, None)
    if prev is None:
        return
    yield prev, None, None, None, None
    while True:
        chunk = []
        for frame in frames:
            chunk.append(frame)
            if len(chunk) == batch_size:
                break
        if not chunk:
            return
        targets = [prev, *chunk[:-1]]
        results = aligner.align_batch([(f.image, t.image) for f, t in zip(chunk, targets)],
                                      batch_size=len(chunk), on_error="return", **align_kw)
        for f, t, res in zip(chunk, targets, results):
            if isinstance(res, IHNError):
                yield f, t.index, None, None, str(res)
            else:
                yield f, t.index, res.tgt_H_src, res, None
        prev = chunk[-1]


def _run_first(aligner, path, every, out_dir, batch_size, align_kw, anchoring: str | None,
               max_side) -> Iterator[dict]:
    ref_H = anchors = ref_frame = previous = None
    for frame, prev_index, prev_H, result, error in _aligned(aligner, path, every, batch_size, align_kw, max_side):
        info = dict(_NO_ANCHOR)
        if ref_H is None:  # the reference itself
            ref_H, ref_frame = np.eye(3), frame.light()
            anchors = Anchors(frame, refine=anchoring) if anchoring else None
        else:
            # A failed link (None) predicts no motion; anchoring may still place the frame.
            ref_H = geo.compose(ref_H, prev_H if prev_H is not None else np.eye(3))
            if anchors is not None:
                ref_H, info = anchors.place(frame, ref_H, None if result is None else result.mask)
            else:
                info = dict(_CHAINED)
        ref_H_read = _as_read(ref_H, frame, ref_frame)
        prev_H_read = None if prev_H is None else _as_read(prev_H, frame, previous)
        rec = _record(frame, ref_frame.index, prev_index, ref_H_read, prev_H_read, result, error, info,
                      aligner.engine.name)
        if out_dir is not None:
            rec["stabilized"] = _stabilize(frame, ref_H_read, ref_frame.full_wh, out_dir)
        previous = frame.light()
        yield rec
