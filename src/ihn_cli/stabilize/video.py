"""Writing the stabilised video: the frames read again, warped by their corrections, cropped, and
encoded with ``cv2.VideoWriter`` at the input's frame rate, atomically.

The encoder writes into a temporary folder next to the output; the finished file is then copied
through :func:`ihn_cli.atomic.atomic_write`, so the output appears complete or not at all.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from ..atomic import atomic_write, check_writable
from ..errors import OutputError

__all__ = ["CODECS", "check_video_output", "write_video"]

#: Output extensions and the FourCC each is written with.
CODECS = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "XVID"}


def check_video_output(path) -> None:
    """Refuse, before any work, an output the writer could not write (extension, folder, permissions)."""
    p = Path(os.fspath(path))
    if p.suffix.lower() not in CODECS:
        raise OutputError(f"cannot write '{p}': unknown video extension '{p.suffix}'",
                          hint="use " + ", ".join(CODECS))
    check_writable(p)


def write_video(frames, corrections: np.ndarray, crop, fps: float, output,
                progress: Callable[[str], None] | None = None) -> int:
    """Warp and write every frame; returns how many were written.

    Args:
        frames: an iterator of :class:`ihn_cli.sequence.Frame` (at their own size), in order.
        corrections: ``(T, 3, 3)``, ``B_k``: frame k's pixel -> the output frame's pixel.
        crop: ``(x, y, w, h)`` of the output frame kept.
    Raises:
        OutputError: the encoder cannot be opened, or writing fails.
    """
    from ..imageio import to_uint8_rgb

    p = Path(os.fspath(output))
    x, y, w, h = crop
    T = np.array([[1, 0, -x], [0, 1, -y], [0, 0, 1]], np.float64)
    n = 0
    with tempfile.TemporaryDirectory(prefix=f".{p.name}.", dir=p.parent) as tmp:
        tmp_file = Path(tmp) / f"video{p.suffix.lower()}"
        writer = cv2.VideoWriter(str(tmp_file), cv2.VideoWriter_fourcc(*CODECS[p.suffix.lower()]), float(fps), (w, h))
        if not writer.isOpened():
            raise OutputError(f"cannot write '{p}': OpenCV cannot encode {p.suffix} here")
        try:
            for fr in frames:
                if n >= len(corrections):
                    break
                bgr = cv2.cvtColor(to_uint8_rgb(fr.as_read), cv2.COLOR_RGB2BGR)
                out = cv2.warpPerspective(bgr, T @ corrections[n], (w, h), flags=cv2.INTER_LINEAR,
                                          borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
                writer.write(out)
                n += 1
                if progress and n % 25 == 0:
                    progress(f"writing frame {n}/{len(corrections)}")
        finally:
            writer.release()
        if not tmp_file.is_file() or tmp_file.stat().st_size == 0:
            raise OutputError(f"cannot write '{p}': the encoder wrote nothing")
        with open(tmp_file, "rb") as src, atomic_write(p, "wb") as dst:
            shutil.copyfileobj(src, dst, 1 << 20)
    return n
