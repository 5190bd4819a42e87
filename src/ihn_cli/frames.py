"""The frames of a sequence: a folder of images (sorted by name) or a video, read one at a time."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .errors import InputError

__all__ = ["VIDEO_EXTS", "Frame", "check_every", "check_sequence", "read_frames"]

VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".ogv")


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


def check_every(every) -> int:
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
    every = check_every(every)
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
