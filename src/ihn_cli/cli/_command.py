"""How the commands show their options: the common ones first, the rarely used ones in named
sections of ``--help``, and former option names still accepted but not shown.

    @click.command(cls=Command, sections={"Advanced": ("iters", "device")})
    @click.option("--pair-dirs", "--pairs", "pair_dirs", cls=Option, former=("--pairs",), ...)

Sections name parameters by their Python name; an option in no section is listed under
"Options". A former name keeps scripts that use it working; ``--help`` and the error messages
show the current name only.
"""

from __future__ import annotations

import click

__all__ = ["Command", "Option"]


class Option(click.Option):
    """A click Option with ``former`` names: accepted on the command line, never shown."""

    def __init__(self, *args, former=(), **kwargs):
        super().__init__(*args, **kwargs)
        self.former = tuple(former)
        unknown = [name for name in self.former if name not in self.opts]
        if unknown:
            raise ValueError(f"former names {unknown} are not names of {self.opts}")

    @property
    def shown_opts(self) -> list[str]:
        return [name for name in self.opts if name not in self.former]

    def get_help_record(self, ctx):
        opts = self.opts
        self.opts = self.shown_opts
        try:
            return super().get_help_record(ctx)
        finally:
            self.opts = opts

    def get_error_hint(self, ctx) -> str:
        return " / ".join(f"'{name}'" for name in self.shown_opts)


class Command(click.Command):
    """A click Command whose ``--help`` lists options in ``sections`` ({title: parameter names})
    after the common ones."""

    def __init__(self, *args, sections=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.sections = {title: tuple(names) for title, names in (sections or {}).items()}
        known = {p.name for p in self.params}
        unknown = [n for names in self.sections.values() for n in names if n not in known]
        if unknown:  # a typo would silently list the option under "Options"
            raise ValueError(f"command {self.name}: sections name unknown parameters {unknown}")

    def format_options(self, ctx, formatter):
        placed = {n for names in self.sections.values() for n in names}
        params = [p for p in self.get_params(ctx) if not isinstance(p, click.Argument)]
        groups = [("Options", [p for p in params if p.name not in placed])]
        groups += [(title, [p for p in params if p.name in names]) for title, names in self.sections.items()]
        for title, group in groups:
            records = [rec for rec in (p.get_help_record(ctx) for p in group) if rec is not None]
            if records:
                with formatter.section(title):
                    formatter.write_dl(records)
