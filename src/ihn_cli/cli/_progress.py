"""Progress on stderr for the commands that run long (``--batch``, ``--sequence``): shown only
where stderr is a terminal, so that logs and pipes get nothing but the records and errors."""

from __future__ import annotations

import sys

__all__ = ["progress"]


class _Quiet:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def advance(self, n: int = 1) -> None:
        pass


class _Shown(_Quiet):
    def __init__(self, label: str, unit: str):
        from rich.console import Console
        from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        self._bar = Progress(SpinnerColumn(), TextColumn(f"{label} {{task.completed}} {unit}"), TimeElapsedColumn(),
                             console=Console(stderr=True), transient=True)
        self._task = None

    def __enter__(self):
        self._bar.__enter__()
        self._task = self._bar.add_task("", total=None)
        return self

    def __exit__(self, *exc):
        return self._bar.__exit__(*exc)

    def advance(self, n: int = 1) -> None:
        self._bar.advance(self._task, n)


def progress(label: str, unit: str, *, stream=None):
    """A context manager with ``advance(n)``: a live count of ``unit`` done on stderr where stderr
    is a terminal, nothing elsewhere. ``stream``: what to test instead of ``sys.stderr``."""
    stream = sys.stderr if stream is None else stream
    try:
        shown = stream.isatty()
    except (AttributeError, ValueError):
        shown = False
    return _Shown(label, unit) if shown else _Quiet()
