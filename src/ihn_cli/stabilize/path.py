"""The camera path of a video: consecutive frames aligned, the links chained to the first frame.

Frames are streamed (:func:`ihn_cli.sequence.read_frames`, working copies of at most ``max_side``
px) and aligned in chunks of :data:`CHUNK` links with ``Aligner.align_batch``: frame ``k`` as the
source, frame ``k - 1`` as the target, so ``prev_H_k`` maps frame ``k``'s pixels to frame
``k - 1``'s, re-expressed in the frames' own pixels. The path is ``C_k = 0_H_k``
(``C_0`` the identity): frame ``k``'s pixel -> frame 0's. A link that fails, or scores below
``min_confidence``, is taken as the identity and reported. Memory: one chunk of frames.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from .. import geometry as geo
from ..errors import IHNError, InputError

__all__ = ["CHUNK", "CameraPath", "camera_path", "video_fps"]

#: Links aligned per ``align_batch`` call.
CHUNK = 8


@dataclass
class CameraPath:
    """``H (T, 3, 3)``: ``C_k``, frame k's pixel -> frame 0's; ``wh`` the frames' size (w, h);
    ``fps``; ``bad_links``: ``[{"frame": k, "reason": ...}]`` (taken as the identity);
    ``confidence (T,)``: each link's score (frame 0: 1)."""

    H: np.ndarray
    wh: tuple[int, int]
    fps: float
    bad_links: list = field(default_factory=list)
    confidence: np.ndarray | None = None


def video_fps(path, default: float = 30.0) -> float:
    """The video's frame rate (``default`` for a folder or a video that does not say)."""
    from ..sequence import check_sequence

    p = check_sequence(path)
    if p.is_dir():
        return float(default)
    cap = cv2.VideoCapture(str(p))
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
    finally:
        cap.release()
    return float(fps) if fps and np.isfinite(fps) and fps > 0 else float(default)


def camera_path(aligner, path, *, max_side: int = 640, fps: float | None = None, min_confidence: float = 0.1,
                progress: Callable[[str], None] | None = None) -> CameraPath:
    """Align every frame of ``path`` (a video or a folder of frames) to the previous one.

    Raises:
        InputError: an unreadable sequence, fewer than two frames, frames of different sizes.
    """
    from ..sequence import read_frames

    rate = fps if fps is not None else video_fps(path)
    links: list[np.ndarray] = [np.eye(3)]
    scores: list[float] = [1.0]
    bad: list[dict] = []
    wh = None
    prev = None
    pending: list[tuple] = []  # (k, src small, tgt small, src full wh)

    def flush():
        results = aligner.align_batch([(s, t) for _, s, t, _ in pending], on_error="return")
        for (k, s, t, full), res in zip(pending, results):
            if isinstance(res, IHNError):
                links.append(np.eye(3)), scores.append(0.0), bad.append({"frame": k, "reason": str(res)})
                continue
            score = float(res.confidence.score) if res.confidence is not None else 1.0
            if score < min_confidence:
                links.append(np.eye(3)), scores.append(score)
                bad.append({"frame": k, "reason": f"confidence {score:.2f} below {min_confidence:g}"})
                continue
            small = (s.shape[1], s.shape[0])
            links.append(geo.resize_H(res.tgt_H_src, small, full, small, full)), scores.append(score)
        pending.clear()

    for fr in read_frames(path, max_side=max_side):
        if wh is None:
            wh = fr.full_wh
        elif fr.full_wh != wh:
            raise InputError(f"frame {fr.index} is {fr.full_wh[0]}x{fr.full_wh[1]}, not {wh[0]}x{wh[1]} as the first")
        if prev is not None:
            pending.append((fr.index, fr.image, prev, wh))
            if len(pending) >= CHUNK:
                flush()
                if progress:
                    progress(f"camera path: frame {fr.index + 1}")
        prev = fr.image
    if pending:
        flush()
    if len(links) < 2:
        raise InputError(f"'{path}' has one frame; stabilising needs at least two")
    C = np.empty((len(links), 3, 3))
    C[0] = np.eye(3)
    for k in range(1, len(links)):
        C[k] = geo.compose(C[k - 1], links[k])
    return CameraPath(C, wh, rate, bad, np.asarray(scores))
