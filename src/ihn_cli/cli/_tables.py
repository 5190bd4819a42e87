"""Tables for people, on stderr, that fit the terminal: never a line wider than it, never a cell
cut to ``0.…``.

A command offers its table in a few layouts, widest first (all the columns; fewer columns with
the rest as notes below; one block per row); :func:`print_fitting` prints the first one that
renders at the console's width without cutting a cell. The width is the terminal's, or
``$COLUMNS``, else 80 (rich's rules).
"""

from __future__ import annotations

__all__ = ["console", "table", "fits", "print_fitting", "key_values"]

# What rich puts where it cuts a cell short.
_ELLIPSIS = "…"
# The narrowest a column whose names may fold onto several lines is made.
_MIN_FOLDED = 12


def console():
    """A rich Console on stderr (the tables never go to stdout, which is for JSON)."""
    from rich.console import Console

    return Console(stderr=True)


def table(columns, rows, *, title=None, text=1, wrap=()):
    """A rich Table in the tool's style: ``columns`` are header strings, the first ``text`` of
    them left-aligned (names) and the others right-aligned (figures); a column named in ``wrap``
    may fold onto several lines (but is never narrower than ``_MIN_FOLDED`` characters: a name
    cut into pieces of a few letters is not read), the others never wrap. ``rows`` are lists of
    strings."""
    from rich import box
    from rich.table import Table

    t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    for i, col in enumerate(columns):
        folds = col in wrap
        t.add_column(col, justify="left" if i < text else "right", no_wrap=not folds,
                     overflow="fold" if folds else "ellipsis", min_width=_MIN_FOLDED if folds else None)
    for row in rows:
        t.add_row(*row)
    return t


def key_values(title: str, pairs) -> object:
    """One row as a block: ``title`` on its own line, then ``name  value`` lines (the narrow layout)."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    grid = Table.grid(padding=(0, 2))
    grid.add_column(no_wrap=True)
    grid.add_column(justify="right", no_wrap=True)
    for key, value in pairs:
        grid.add_row(f"  {key}", value)
    return Group(Text(title, overflow="fold"), grid)


def fits(con, renderable) -> bool:
    """Whether ``renderable`` renders at ``con``'s width with no cell cut short and no line wider
    (rich would crop it)."""
    from rich.segment import Segment

    for line in Segment.split_lines(con.render(renderable, con.options)):
        if Segment.get_line_length(line) > con.width or any(_ELLIPSIS in seg.text for seg in line):
            return False
    return True


def print_fitting(con, *layouts) -> None:
    """Print the first of ``layouts`` (renderables, widest first) that :func:`fits`; else the last."""
    for layout in layouts[:-1]:
        if fits(con, layout):
            con.print(layout)
            return
    con.print(layouts[-1])
