"""The CLI's one error edge: library errors become one stderr line and an exit code."""

from __future__ import annotations

import contextlib
import os
import sys

import click

from ..errors import IHNError

__all__ = ["CLIError", "error_edge", "BROKEN_PIPE_EXIT"]

#: Exit code after the reader of stdout went away: 128 + SIGPIPE (13), what a shell shows
#: for a process that the signal killed.
BROKEN_PIPE_EXIT = 141


class CLIError(click.ClickException):
    """A click exception that prints ``Error: <message>`` and exits with ``exit_code``."""

    def __init__(self, message: str, exit_code: int = 1):
        super().__init__(message)
        self.exit_code = exit_code


@contextlib.contextmanager
def error_edge():
    """Turn :class:`IHNError` into ``Error: <message> (<hint>)`` with the error's exit code, and
    anything unexpected into ``Error: unexpected <Type>: <message>`` with exit code 1.

    click's own exceptions (usage errors exit 2, ``--help``, ``ctx.exit``, Abort) pass through.
    With ``IHN_DEBUG=1`` unexpected exceptions are re-raised, so Python prints the traceback.
    A reader that closed stdout early (``ihn align --batch ... | head -1``) ends the command
    quietly with exit code 141, as a shell reports a process killed by SIGPIPE.
    """
    try:
        yield
        _flush_stdout()
    except BrokenPipeError:
        _quiet_broken_pipe()
    except click.exceptions.Exit:  # ctx.exit(): a clean end, so flush as above
        _flush_stdout()
        raise
    except (click.ClickException, click.Abort):
        raise
    except IHNError as e:
        raise CLIError(str(e), e.exit_code) from e
    except Exception as e:
        if os.environ.get("IHN_DEBUG") == "1":
            raise
        # One line, whatever the exception's text.
        text = " ".join(str(e).split())
        message = f"unexpected {type(e).__name__}" + (f": {text}" if text else "")
        raise CLIError(message + " (set IHN_DEBUG=1 for a traceback)", 1) from e


def _flush_stdout():
    """Push out buffered output while a closed pipe can still be handled quietly (the
    interpreter's own flush at exit would print "Exception ignored ... BrokenPipeError")."""
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _quiet_broken_pipe()
    except ValueError:  # stdout was closed: nothing left to flush
        pass


def _quiet_broken_pipe():
    """Exit with :data:`BROKEN_PIPE_EXIT` and no message after stdout's reader went away.

    The Python docs' recipe (signal module, "Note on SIGPIPE"): point stdout's file descriptor
    at devnull, so that the interpreter's final flush of what is still buffered succeeds
    instead of raising BrokenPipeError a second time (and printing "Exception ignored ...").
    """
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):  # replaced (e.g. a test runner's) or closed stdout
        fd = None
    if fd is not None:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    raise click.exceptions.Exit(BROKEN_PIPE_EXIT)
