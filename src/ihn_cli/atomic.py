"""Writing a file so that it appears complete or not at all, and checking a destination before
the work that fills it.

:func:`atomic_write` is the one implementation of atomic writes: images, JSON, ONNX graphs,
weights files and training checkpoints all go through it. A temporary file ``.NAME.XXXXXXXX.tmp``
next to the destination is written, fsync'ed and renamed over it; on any exception (Ctrl-C and
SIGTERM included) it is removed. Every failure is an :class:`~ihn_cli.errors.OutputError` with a
one-line message that names the file. Imports neither OpenCV nor Pillow.
"""

from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path
from typing import IO, Iterator

from .errors import OutputError, one_line, shown, stat_or_none

__all__ = ["TEMP_SUFFIX", "atomic_write", "write_bytes", "check_destination", "check_writable", "remove_stale_temps"]


def check_destination(p: Path) -> None:
    """The checks :func:`atomic_write` makes before creating its temporary file: the folder exists
    and is one, and ``p`` is not a folder. Raises OutputError."""
    parent = p.parent
    parent_st = stat_or_none(parent, str(parent), OutputError)
    if parent_st is None:
        raise OutputError(f"cannot write '{p}': directory '{parent}' does not exist")
    if not stat.S_ISDIR(parent_st.st_mode):
        raise OutputError(f"cannot write '{p}': '{parent}' is not a directory")
    st = stat_or_none(p, str(p), OutputError)
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise OutputError(f"cannot write '{p}': it is a directory")


def check_writable(path) -> None:
    """Refuse, before any work, a destination that :func:`atomic_write` could not write: the
    checks of its destination, then a real try: a temporary file is created next to ``path``
    and removed at once (permissions, a read-only file system, a name too long for it).

    Raises:
        OutputError: with the message :func:`atomic_write` would give.
    """
    p = Path(os.fspath(path))
    check_destination(p)
    fd, tmp = _make_temp(p)
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def _default_file_mode() -> int:
    # mkstemp creates 0600 files; a plain open() would give 0666 minus the umask.
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _make_temp(p: Path) -> tuple[int, str]:
    """A new temporary file ``.NAME.XXXXXXXX.tmp`` next to ``p``: ``(fd, path)``. Raises OutputError."""
    import tempfile  # here: its imports (shutil, random, bz2, lzma) are not needed by a run that writes nothing

    try:
        return tempfile.mkstemp(prefix=f".{p.name}.", suffix=TEMP_SUFFIX, dir=p.parent)
    except PermissionError:
        raise OutputError(f"cannot write {shown(str(p))}: permission denied") from None
    except OSError as e:
        raise OutputError(f"cannot write {shown(str(p))}: {e.strerror or one_line(e)}") from None


#: The suffix of :func:`atomic_write`'s temporary files (``.NAME.XXXXXXXX.tmp``).
TEMP_SUFFIX = ".tmp"


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb", *, encoding: str | None = "utf-8") -> Iterator[IO]:
    """Open ``path`` for writing so that it appears complete or not at all.

    The one implementation of atomic writes: images, JSON, weights files and training
    checkpoints all go through it. Yields a file object for a temporary file
    ``.NAME.XXXXXXXX.tmp`` in the same directory; when the block ends without an exception the
    data is flushed, fsync'ed and renamed over ``path`` (which keeps its permissions if it
    existed). On any exception, KeyboardInterrupt included (the CLI raises one for SIGTERM too),
    the temporary file is removed, ``path`` is left as it was, and the exception propagates
    (an ``OSError`` as :class:`OutputError`).

    Args:
        path: the destination file.
        mode: ``"wb"`` (bytes) or ``"w"`` (text, with ``encoding``).
    Raises:
        OutputError: the directory is missing, not a directory or not writable, ``path`` is
            a directory, or writing / renaming fails.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write mode must be 'wb' or 'w', got {mode!r}")
    p = Path(os.fspath(path))
    check_destination(p)
    try:
        file_mode = p.stat().st_mode & 0o7777 if p.exists() else _default_file_mode()
    except OSError:
        file_mode = _default_file_mode()

    tmp = None
    try:
        fd, tmp = _make_temp(p)
        with os.fdopen(fd, mode, encoding=None if "b" in mode else encoding) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode)
        os.replace(tmp, p)
        tmp = None
    except OSError as e:
        raise OutputError(f"cannot write {shown(str(p))}: {e.strerror or one_line(e)}") from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def remove_stale_temps(path) -> list[str]:
    """Remove the temporary files that interrupted :func:`atomic_write` calls (a kill -9, a power
    cut) left next to ``path``; returns their paths. Only names of the exact form
    ``.NAME.XXXXXXXX.tmp`` are touched. Run it only when no other process writes ``path``."""
    p = Path(os.fspath(path))
    removed = []
    prefix = f".{p.name}."
    try:
        names = os.listdir(p.parent)
    except OSError:
        return removed
    for n in names:
        middle = n[len(prefix):-len(TEMP_SUFFIX)] if n.startswith(prefix) and n.endswith(TEMP_SUFFIX) else ""
        if len(middle) == 8 and middle.replace("_", "").isalnum():
            with contextlib.suppress(OSError):
                os.unlink(p.parent / n)
                removed.append(str(p.parent / n))
    return removed


def write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_write`), creating its folder first.
    Raises OutputError."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot write '{path}': {e.strerror or e}") from None
    with atomic_write(path, "wb") as f:
        f.write(data)
