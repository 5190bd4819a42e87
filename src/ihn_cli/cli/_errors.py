"""The CLI's one error edge: library errors become one stderr line and an exit code."""

from __future__ import annotations

import contextlib
import os

import click

from ..errors import IHNError

__all__ = ["CLIError", "error_edge"]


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
    """
    try:
        yield
    except (click.ClickException, click.exceptions.Exit, click.Abort):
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
