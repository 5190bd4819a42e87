"""Opening the small input files the tool reads besides images: a batch list, a matrix, a
ground-truth homography or list. One mapping from the system's refusal to a one-line InputError,
so that every such file fails the same way.
"""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

from .errors import InputError

__all__ = ["read_text", "open_binary"]


def read_text(path, what: str) -> str:
    """The whole file as UTF-8 text.

    Args:
        path: the file.
        what: what the file is, for the message ("matrix file", "ground-truth list", ...).
    Raises:
        InputError: ``{what} not found: 'PATH'``, ``{what} 'PATH' is a directory``, or
        ``cannot read {what} 'PATH': WHY`` (permissions, not UTF-8, a NUL byte in the name, ...).
    """
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except (OSError, ValueError) as e:  # UnicodeDecodeError is a ValueError
        raise _refusal(e, what, p) from None


def open_binary(path, what: str) -> BinaryIO:
    """The file opened for reading bytes; raises InputError as :func:`read_text` does."""
    p = Path(path)
    try:
        return open(p, "rb")
    except (OSError, ValueError) as e:
        raise _refusal(e, what, p) from None


def _refusal(e: Exception, what: str, p: Path) -> InputError:
    if isinstance(e, FileNotFoundError):
        return InputError(f"{what} not found: '{p}'")
    if isinstance(e, IsADirectoryError):
        return InputError(f"{what} '{p}' is a directory")
    if isinstance(e, UnicodeDecodeError):
        why = f"not UTF-8 text (byte {e.start})"
    else:
        why = getattr(e, "strerror", None) or str(e)
    return InputError(f"cannot read {what} '{p}': {why}")
