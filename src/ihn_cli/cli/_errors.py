"""The CLI's one error edge: library errors become one stderr line and an exit code."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

import click

from ..errors import IHNError

__all__ = ["CLIError", "Terminated", "error_edge", "one_line_usage", "BROKEN_PIPE_EXIT", "INTERRUPT_EXIT",
           "TERMINATE_EXIT"]

#: Exit code after the reader of stdout went away: 128 + SIGPIPE (13), what a shell shows
#: for a process that the signal killed.
BROKEN_PIPE_EXIT = 141
#: Exit codes after Ctrl-C (128 + SIGINT) and after SIGTERM (128 + SIGTERM), as a shell reports them.
INTERRUPT_EXIT = 130
TERMINATE_EXIT = 143


class Terminated(KeyboardInterrupt):
    """Raised by the SIGTERM handler :func:`error_edge` installs: a KeyboardInterrupt, so that
    every ``finally`` (temporary files of atomic writes, checkpoints) runs as on Ctrl-C."""


class CLIError(click.ClickException):
    """A click exception that prints ``Error: <message>`` and exits with ``exit_code``."""

    def __init__(self, message: str, exit_code: int = 1):
        super().__init__(message)
        self.exit_code = exit_code


@contextlib.contextmanager
def error_edge():
    """Turn :class:`IHNError` into ``Error: <message> (<hint>)`` with the error's exit code, and
    anything unexpected into ``Error: unexpected <Type>: <message>`` with exit code 1.

    Usage errors become one line too, ``Error: <message> (see 'ihn CMD --help')``, exit 2;
    click's other exceptions (``--help``, ``ctx.exit``, Abort) pass through. Ctrl-C ends the
    command with ``Error: interrupted`` and exit code 130, SIGTERM (handled like Ctrl-C while
    the command runs) with ``Error: terminated`` and 143; what was printed so far stays whole
    lines, and temporary files are removed on the way out.
    With ``IHN_DEBUG=1`` unexpected exceptions are re-raised, so Python prints the traceback.
    A reader that closed stdout early (``ihn align --batch ... | head -1``) ends the command
    quietly with exit code 141, as a shell reports a process killed by SIGPIPE.
    """
    previous = _catch_sigterm()
    try:
        yield
        _flush_stdout()
    except BrokenPipeError:
        _quiet_broken_pipe()
    except click.exceptions.Exit:  # ctx.exit(): a clean end, so flush as above
        _flush_stdout()
        raise
    except Terminated:
        _flush_stdout()
        raise CLIError("terminated (SIGTERM)", TERMINATE_EXIT) from None
    except (KeyboardInterrupt, click.Abort):  # click turns Ctrl-C at a prompt into Abort
        _flush_stdout()
        raise CLIError("interrupted", INTERRUPT_EXIT) from None
    except click.UsageError as e:
        raise one_line_usage(e) from None
    except click.ClickException:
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
    finally:
        _restore_sigterm(previous)


def one_line_usage(e: click.UsageError) -> CLIError:
    """A usage error as one line, ``<message> (see 'ihn CMD --help')``, exit code 2."""
    message = " ".join(e.format_message().split()).rstrip(".")
    ctx = e.ctx
    if ctx is not None and ctx.command is not None:
        names = ctx.command.get_help_option_names(ctx)
        if names:
            message += f" (see '{ctx.command_path} {max(names, key=len)}')"
    return CLIError(message, e.exit_code)


def _raise_terminated(signum, frame):
    raise Terminated()


def _catch_sigterm():
    """Install :func:`_raise_terminated` for SIGTERM where SIGTERM still has its default action
    (the main thread only); returns what to restore, or None when nothing was installed."""
    if threading.current_thread() is not threading.main_thread():
        return None
    try:
        if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
            return None  # someone (a host program, a test runner) handles it already
        return signal.signal(signal.SIGTERM, _raise_terminated)
    except (ValueError, OSError, AttributeError):
        return None


def _restore_sigterm(previous) -> None:
    if previous is not None:
        with contextlib.suppress(ValueError, OSError):
            signal.signal(signal.SIGTERM, previous)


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
