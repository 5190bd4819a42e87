"""What the ``ihn`` process sets up before it imports anything heavy: Ctrl-C before the error edge
runs, and a standard output that was closed at start.

This module imports only what the interpreter has loaded before any of the package's code runs
(``_signal``, not ``signal``, which imports enum), so that :func:`catch_early_ctrl_c` covers the
imports of click and the rest.
"""

from __future__ import annotations

import _signal
import errno
import io
import os
import sys

__all__ = ["interrupted_early", "set_sigint", "catch_early_ctrl_c", "ClosedStdout", "guard_closed_stdout"]

#: 128 + SIGINT, as a shell reports a process Ctrl-C ended.
_INTERRUPT_EXIT = 130


def interrupted_early(signum, frame):
    """The SIGINT handler while nothing needs cleaning up (imports, option parsing): the one line
    ``Error: interrupted`` and exit code 130 at once, instead of a traceback from inside an import."""
    try:
        os.write(2, b"Error: interrupted\n")
    except OSError:
        pass
    os._exit(_INTERRUPT_EXIT)


def set_sigint(handler):
    """Install ``handler`` for SIGINT (main thread only); returns the previous one, or None where
    nothing was installed (another thread, no signals here)."""
    if handler is None:
        return None
    try:
        return _signal.signal(_signal.SIGINT, handler)
    except (ValueError, OSError, AttributeError, TypeError):  # ValueError: not the main thread
        return None


def catch_early_ctrl_c():
    """Install :func:`interrupted_early` unless someone else already handles SIGINT (a host program,
    a test runner): only Python's default handler is replaced. Returns what to restore, or None."""
    try:
        current = _signal.getsignal(_signal.SIGINT)
    except (ValueError, AttributeError):
        return None
    if current is not _signal.default_int_handler and current is not interrupted_early:
        return None
    return set_sigint(interrupted_early)


class ClosedStdout(io.TextIOBase):
    """Standard output when the process started with it closed (``ihn ... >&-``): writing raises
    ``OSError(EBADF)``, which the error edge reports as one line with exit code 4; a command that
    prints nothing runs as usual."""

    closed_at_start = True

    def writable(self) -> bool:
        return True

    def write(self, s):
        raise OSError(errno.EBADF, "standard output is closed")

    def flush(self):
        pass


def guard_closed_stdout() -> None:
    """Where file descriptor 1 was closed at start (``sys.stdout`` is None): hold it with
    ``/dev/null``, so that no file the command opens lands on it, and put a :class:`ClosedStdout` in
    ``sys.stdout``."""
    if sys.stdout is not None:
        return
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        if fd != 1:
            os.dup2(fd, 1)
            os.close(fd)
    except OSError:
        pass
    sys.stdout = ClosedStdout()
