"""Typed library errors. The CLI turns each into one line ``Error: ...`` and its exit code;
:func:`shown` and :func:`one_line` put a file name and a system's message into that line, and
:func:`stat_or_none` turns the system's refusal of a file name into the right one.

Exit codes (documented in docs/cli.md):

====  =======================  ==============================================================
code  class                    when
====  =======================  ==============================================================
1     IHNError                 anything else the library reports (also: a batch with failures)
2     (click usage error)      bad options or arguments
3     InputError               a missing, unreadable, truncated, empty, tiny or oversized image
4     OutputError              an output path that cannot be written, or stdout closed or full
5     MatrixError              a malformed, non-finite or singular matrix
6     ModelError               an unknown model name, or no trained weights for it
7     WeightsError             a missing, corrupt, tampered or mismatched weights file
8     EstimateError            the network produced a non-finite or degenerate estimate, or
                               training diverged (its loss or weights not finite)
9     LowConfidenceError       the estimate's confidence is below --min-confidence
130   (Ctrl-C)                 interrupted; what was printed so far is whole lines
141   (SIGPIPE)                the reader of stdout went away (``| head``)
143   (SIGTERM)                terminated; temporary files removed, no partial output
====  =======================  ==============================================================
"""

from __future__ import annotations

import errno
import os
from pathlib import Path


class IHNError(Exception):
    """Base of every error the library raises on purpose."""

    exit_code = 1

    def __init__(self, message: str, hint: str | None = None):
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return self.message if not self.hint else f"{self.message} ({self.hint})"


class InputError(IHNError):
    exit_code = 3


class OutputError(IHNError):
    exit_code = 4


class MatrixError(IHNError):
    exit_code = 5


class ModelError(IHNError):
    exit_code = 6


class WeightsError(IHNError):
    exit_code = 7


class EstimateError(IHNError):
    exit_code = 8


class LowConfidenceError(IHNError):
    exit_code = 9


#: Longest name a message quotes in full; longer ones are cut in the middle.
MAX_NAME_SHOWN = 120


def shown(name: str) -> str:
    """``'name'`` for a message, cut to :data:`MAX_NAME_SHOWN` characters, NUL bytes escaped."""
    name = name.replace("\0", "\\0")
    if len(name) <= MAX_NAME_SHOWN:
        return f"'{name}'"
    half = MAX_NAME_SHOWN // 2
    return f"'{name[:half]}...{name[-half:]}' ({len(name)} characters)"


def one_line(e: BaseException) -> str:
    """An exception's text on one line (its type's name when it has none)."""
    text = " ".join(str(e).split())
    return text or type(e).__name__


def stat_or_none(p: Path, name: str, error: type) -> os.stat_result | None:
    """``os.stat(p)``, or None when nothing is there; a name the system refuses (a NUL byte, a
    name or path too long, a symlink loop) raises ``error``: :class:`InputError` ("cannot read
    ...") or :class:`OutputError` ("cannot write ...")."""
    verb = "write" if error is OutputError else "read"
    try:
        return p.stat()
    except (FileNotFoundError, NotADirectoryError):
        return None
    except ValueError:  # os.stat's "embedded null byte"
        raise error(f"cannot {verb} {shown(name)}: the name holds a NUL byte") from None
    except OSError as e:
        if e.errno == errno.ELOOP:
            why = "too many levels of symbolic links (a symlink loop)"
        elif e.errno == errno.ENAMETOOLONG:
            why = "file name too long"
        elif isinstance(e, PermissionError):
            why = "permission denied"
        else:
            why = e.strerror or one_line(e)
        raise error(f"cannot {verb} {shown(name)}: {why}") from None
