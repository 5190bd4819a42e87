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
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from . import geometry as geo
from .errors import IHNError, InputError, OutputError

__all__ = ["VIDEO_EXTS", "REFERENCES", "ANCHORS", "ANCHOR_REFINES", "MIN_ANCHOR_OVERLAP", "KEYFRAME_OVERLAP", "ANCHOR_MAX_SHIFT_MODEL_PX",
           "ANCHOR_NCC_TOLERANCE", "Frame", "check_sequence", "read_frames", "chain_to_reference", "overlap", "Anchors",
           "prepare_output_dir", "run_sequence"]

VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".ogv")
REFERENCES = ("first", "middle")
#: ``keyframes``: refine each frame against the reference (or a key frame) where they overlap;
#: ``chain``: the product of the links only.
ANCHORS = ("keyframes", "chain")
#: The refinements that can anchor a frame (the links' ``refine``; ``none`` chains every frame).
ANCHOR_REFINES = ("fullres", "ecc")
#: A frame is refined against an anchor frame when it covers at least this share of the anchor's area.
MIN_ANCHOR_OVERLAP = 0.5
#: A placed frame covering less than this share of the latest key frame (or the reference) becomes the key frame.
KEYFRAME_OVERLAP = 0.8
#: The anchoring refinement may move a corner at most this far from the chain's prediction, px of a
#: 128 px frame (scaled to the anchor's long side): the prediction is off by about one link's error.
ANCHOR_MAX_SHIFT_MODEL_PX = 2.0
#: The anchoring refinement is kept unless it lowers the agreement by more than this: from a start
#: a fraction of a pixel off, the agreement is no guide (under noise and JPEG blocks it can be
#: higher 0.2 px off than at the truth: interpolating between pixels smooths them), while a wrong
#: optimum costs far more.
ANCHOR_NCC_TOLERANCE = 2e-3


@dataclass
class Frame:
    """One frame: its 0-based index in the whole sequence (every frame counted, processed or not),
    the image (as read: RGB or gray, uint8 or uint16), its file name (folders) and its time in
    seconds (videos: index / fps). ``full``: the frame as read where ``image`` is a smaller working
    copy of it (:func:`read_frames`' ``max_side``), else None."""

    index: int
    image: np.ndarray
    file: str | None = None
    time_s: float | None = None
    full: np.ndarray | None = None

    @property
    def wh(self) -> tuple[int, int]:
        return int(self.image.shape[1]), int(self.image.shape[0])

    @property
    def as_read(self) -> np.ndarray:
        """The frame at its own size: ``full``, or ``image`` where that is the frame itself."""
        return self.image if self.full is None else self.full

    @property
    def full_wh(self) -> tuple[int, int]:
        """The frame's own size ``(w, h)``: what the records and the stabilised frames are in."""
        return int(self.as_read.shape[1]), int(self.as_read.shape[0])

    def light(self) -> "Frame":
        """The same frame with its pixels replaced by 0-stride arrays of their shapes (no memory)."""
        def empty(a):
            return None if a is None else np.broadcast_to(np.zeros((), a.dtype), a.shape)

        return Frame(self.index, empty(self.image), self.file, self.time_s, empty(self.full))


def _check_every(every) -> int:
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise InputError(f"every must be an integer >= 1, not {every!r}")
    return int(every)


def check_sequence(path) -> Path:
    """``path`` as a Path when it is a folder or a file with a video extension, else InputError."""
    p = Path(os.fspath(path))
    if p.is_dir():
        return p
    if not p.exists():
        raise InputError(f"sequence not found: '{p}'")
    if p.suffix.lower() not in VIDEO_EXTS:
        raise InputError(f"not a folder or a video: '{p}'", hint="video extensions: " + ", ".join(VIDEO_EXTS))
    return p


def read_frames(path, every: int = 1, max_side: int | None = None) -> Iterator[Frame]:
    """The frames of ``path``: a folder (its images sorted by name) or a video file (read with
    ``cv2.VideoCapture``, converted to RGB); only every ``every``-th frame (indices 0, N, 2N, ...).
    With ``max_side``, a frame with a longer side is given as a working copy of that long side
    (area averaging), the frame as read in its ``full``.

    Raises:
        InputError: a missing path, a folder without images, a video that cannot be opened or
            has no frames, or an unreadable image in the folder.
    """
    every = _check_every(every)
    p = check_sequence(path)
    from .imageio import image_size, reduce_image

    def frame(k, img, file, time_s):
        if max_side is None or max(image_size(img)) <= max_side:
            return Frame(k, img, file=file, time_s=time_s)
        return Frame(k, reduce_image(img, max_side), file=file, time_s=time_s, full=img)

    if p.is_dir():
        from .data import list_images
        from .imageio import read_image

        files = list_images(str(p))
        if not files:
            raise InputError(f"no images in folder '{p}'")
        for k, f in enumerate(files):
            if k % every == 0:
                yield frame(k, read_image(f), f, None)
        return
    cap = _open_video(p)
    try:
        fps = cap.get(cv2.CAP_PROP_FPS)
        k = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            if k % every == 0:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr.ndim == 3 else bgr
                yield frame(k, rgb, None, (k / fps) if fps and fps > 0 else None)
            k += 1
        if k == 0:
            raise InputError(f"no frames could be read from video '{p}'")
    finally:
        cap.release()


def _open_video(p: Path):
    """An opened ``cv2.VideoCapture`` of the regular file ``p``; InputError when it is not a regular
    file (a FIFO would block the open) or cannot be opened. FFmpeg's own complaints about a broken
    file (``moov atom not found``) are kept off stderr: the one line is the InputError's."""
    import stat

    from .textfiles import file_kind

    try:
        mode = os.stat(p).st_mode
    except OSError as e:
        raise InputError(f"cannot open video '{p}': {e.strerror or e}") from None
    if not stat.S_ISREG(mode):
        raise InputError(f"cannot open video '{p}': it is {file_kind(mode)}, not a regular file")
    with _stderr_silenced():
        cap = cv2.VideoCapture(str(p))
        opened = cap.isOpened()
    if not opened:
        cap.release()
        raise InputError(f"cannot open video '{p}'")
    return cap


class _stderr_silenced:
    """File descriptor 2 pointed at /dev/null for the block (what C libraries print there)."""

    def __enter__(self):
        import sys

        self.saved = None
        try:
            sys.stderr.flush()
            self.saved = os.dup(2)
            devnull = os.open(os.devnull, os.O_WRONLY)
        except (OSError, ValueError, AttributeError):
            if self.saved is not None:
                os.close(self.saved)
                self.saved = None
            return self
        os.dup2(devnull, 2)
        os.close(devnull)
        return self

    def __exit__(self, *exc):
        if self.saved is not None:
            os.dup2(self.saved, 2)
            os.close(self.saved)
        return False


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


def overlap(a_H_k, k_wh, a_wh) -> float:
    """The share of the ``a_wh = (w, h)`` anchor frame's area that the ``k_wh`` frame covers when
    placed by ``a_H_k`` (frame k's pixel -> the anchor's pixel); 0.0 for an improper homography."""
    if not geo.is_proper(a_H_k, k_wh):
        return 0.0
    quad = geo.project(np.asarray(a_H_k, np.float64), geo.image_corners(k_wh[1], k_wh[0])).astype(np.float32)
    box = geo.image_corners(a_wh[1], a_wh[0]).astype(np.float32)
    area, _ = cv2.intersectConvexConvex(quad, box)
    return float(max(area, 0.0) / ((a_wh[0] - 1) * (a_wh[1] - 1)))


@dataclass
class _Anchor:
    index: int
    gray: np.ndarray  # (h, w) float32 in [0, 1], full size
    ref_H: np.ndarray  # this anchor's pixel -> the reference's pixel

    @property
    def wh(self) -> tuple[int, int]:
        return int(self.gray.shape[1]), int(self.gray.shape[0])


class Anchors:
    """The reference frame and the latest key frame; places frames against them (see the module's docstring).

    Args:
        reference: the reference frame.
        keyframes: whether key frames are made (else only the reference is an anchor).
        refine: the anchoring refinement, one of :data:`ANCHOR_REFINES`.
    """

    def __init__(self, reference: Frame, keyframes: bool = True, refine: str = "fullres"):
        from .photometric import gray_float

        if refine not in ANCHOR_REFINES:
            raise InputError(f"cannot anchor with refine {refine!r}", hint="use " + ", ".join(ANCHOR_REFINES))
        self._gray = lambda img: gray_float(img)[0]  # noqa: E731
        self.reference = _Anchor(reference.index, self._gray(reference.image), np.eye(3))
        self.key: _Anchor | None = None
        self.keyframes = keyframes
        self.refine = refine

    def _refine(self, gray, anchor: _Anchor, a_H_k, src_mask):
        """The anchoring refinement of ``a_H_k`` (frame -> anchor pixels): a RefineResult."""
        max_shift_px = ANCHOR_MAX_SHIFT_MODEL_PX * max(anchor.wh) / 128.0
        if self.refine == "fullres":
            from .fullres import refine_fullres

            return refine_fullres(gray, anchor.gray, a_H_k, max_shift_px=max_shift_px,
                                  ncc_tolerance=ANCHOR_NCC_TOLERANCE)
        from .refine import MAX_SIDE, refine_ecc

        # The prediction is about a link's error off: one level at the working size (coarser
        # levels would only lose precision).
        return refine_ecc(gray, anchor.gray, a_H_k, src_mask=src_mask, min_level_side=MAX_SIDE,
                          max_shift_px=max_shift_px, ncc_tolerance=ANCHOR_NCC_TOLERANCE)

    def place(self, frame: Frame, ref_H_pred, src_mask=None) -> tuple[np.ndarray, dict]:
        """``(ref_H_k, info)`` for ``frame`` from the chain's prediction ``ref_H_pred`` (``(3, 3)``).

        ``info`` is ``{"anchor": "reference" | "keyframe" | "chain", "anchor_frame": index or None,
        "anchor_status": ...}``: ``ok`` when refined against an anchor, else why not (``overlap``:
        no anchor overlaps enough; or the refinement's ``failed``, ``diverged``, ``worse``).
        """
        gray = self._gray(frame.image)
        k_wh = (int(gray.shape[1]), int(gray.shape[0]))
        ref_H_pred = geo.normalize(np.asarray(ref_H_pred, np.float64))
        status = "overlap"
        ref_H, info = ref_H_pred, None
        for a in [self.reference] + ([self.key] if self.key is not None else []):
            a_H_k = geo.compose(geo.invert(a.ref_H), ref_H_pred)
            if overlap(a_H_k, k_wh, a.wh) < MIN_ANCHOR_OVERLAP:
                continue
            r = self._refine(gray, a, a_H_k, src_mask)
            if r.refined:
                ref_H = geo.compose(a.ref_H, r.tgt_H_src)
                info = {"anchor": "reference" if a is self.reference else "keyframe", "anchor_frame": a.index,
                        "anchor_status": "ok"}
                break
            status = r.status
        if info is None:
            info = {"anchor": "chain", "anchor_frame": None, "anchor_status": status}
        if self.keyframes:
            latest = self.key if self.key is not None else self.reference
            cover = overlap(geo.compose(geo.invert(latest.ref_H), ref_H), k_wh, latest.wh)
            # An anchored frame takes over before the key frame goes out of reach; a chained one
            # only once nothing is left to anchor to.
            if cover < (KEYFRAME_OVERLAP if info["anchor"] != "chain" else MIN_ANCHOR_OVERLAP):
                self.key = _Anchor(frame.index, gray, ref_H)
        return ref_H, info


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
        "refined": None,
        "refine_status": None,
        "elapsed_ms": None,
        "engine": engine,
        "stabilized": None,
    }
    if result is not None:
        d = result.to_dict()
        rec.update(confidence=d["confidence"], refined=d["refined"], refine_status=d["refine_status"],
                   elapsed_ms=round(d["elapsed_ms"], 3))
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
            pixels. None: the frames as read.
        align_kw: ``iters``, ``scales``, ``init``, ``refine``, ``confidence`` for ``align_batch``.
    Yields:
        ``{"frame", "file", "time_s", "size", "reference", "previous", "H_to_reference",
        "H_to_previous", "anchor", "anchor_frame", "anchor_status", "confidence", "refined",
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
    every = _check_every(every)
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
