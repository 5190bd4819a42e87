"""The CLI's one error edge: library errors become one stderr line and an exit code."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

import click

from ..errors import IHNError
from ._early import interrupted_early, set_sigint

__all__ = ["CLIError", "Terminated", "error_edge", "one_line_usage", "stdout_error", "BROKEN_PIPE_EXIT",
           "INTERRUPT_EXIT", "TERMINATE_EXIT"]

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
    early = _python_ctrl_c()
    try:
        yield
        _flush_stdout(strict=True)
    except BrokenPipeError:
        _quiet_broken_pipe()
    except click.exceptions.Exit:  # ctx.exit(): a clean end, so flush as above
        _flush_stdout(strict=True)
        raise
    except Terminated:
        _flush_stdout()
        raise CLIError("terminated (SIGTERM)", TERMINATE_EXIT) from None
    except (KeyboardInterrupt, click.Abort):  # click turns Ctrl-C at a prompt into Abort
        _flush_stdout()
        raise CLIError("interrupted", INTERRUPT_EXIT) from None
    except OSError as e:
        if not _stdout_failed(e):
            _unexpected(e)
        raise stdout_error(e) from None
    except click.UsageError as e:
        raise one_line_usage(e) from None
    except click.ClickException:
        raise
    except IHNError as e:
        raise CLIError(str(e), e.exit_code) from e
    except Exception as e:
        _unexpected(e)
    finally:
        _restore_sigterm(previous)
        set_sigint(early)


def _unexpected(e: Exception):
    """Re-raise ``e`` under IHN_DEBUG=1, else raise ``Error: unexpected <Type>: <message>``, exit 1."""
    if os.environ.get("IHN_DEBUG") == "1":
        raise e
    # One line, whatever the exception's text.
    text = " ".join(str(e).split())
    message = f"unexpected {type(e).__name__}" + (f": {text}" if text else "")
    raise CLIError(message + " (set IHN_DEBUG=1 for a traceback)", 1) from e


def _python_ctrl_c():
    """While a command runs, Ctrl-C is Python's KeyboardInterrupt (so that every ``finally`` runs),
    where the process had :func:`~ihn_cli.cli._early.interrupted_early`; returns what to restore."""
    try:
        if signal.getsignal(signal.SIGINT) is not interrupted_early:
            return None
    except (ValueError, AttributeError):
        return None
    return set_sigint(signal.default_int_handler)


def _stdout_failed(e: OSError) -> bool:
    """Whether ``e`` is standard output failing: it was closed at start, ``e`` was raised while
    writing to it (a frame of the traceback holds it as its ``file``), or it cannot be flushed."""
    if getattr(sys.stdout, "closed_at_start", False):
        return True
    tb = e.__traceback__
    while tb is not None:
        if tb.tb_frame.f_locals.get("file") is sys.stdout:
            return True
        tb = tb.tb_next
    try:
        sys.stdout.flush()
    except (OSError, ValueError):
        return True
    except AttributeError:  # no stdout at all: the error is not its
        return False
    return False


def stdout_error(e: OSError) -> CLIError:
    """``Error: cannot write standard output: WHY``, exit 4; what stdout still buffers is dropped
    (its file descriptor pointed at /dev/null), so that the interpreter's last flush stays quiet."""
    from ..errors import OutputError

    _drop_stdout()
    why = "it is closed" if getattr(sys.stdout, "closed_at_start", False) else (e.strerror or str(e))
    return CLIError(f"cannot write standard output: {why}", OutputError.exit_code)


def _drop_stdout() -> None:
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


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


def _flush_stdout(strict: bool = False):
    """Push out buffered output while a closed pipe can still be handled quietly (the
    interpreter's own flush at exit would print "Exception ignored ... BrokenPipeError").
    Another failure (a full disk: ``> /dev/full``) is ``Error: cannot write standard output``
    with ``strict``, else (the command ends for another reason) dropped."""
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _quiet_broken_pipe()
    except ValueError:  # stdout was closed: nothing left to flush
        pass
    except OSError as e:
        if strict:
            raise stdout_error(e) from None
        _drop_stdout()
    except AttributeError:  # no stdout at all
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
