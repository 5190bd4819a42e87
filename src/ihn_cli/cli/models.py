"""``ihn models``: the model registry (reads ``registry.json`` only; no torch)."""

from __future__ import annotations

import click

from ._options import echo_json

__all__ = ["models"]


@click.command()
@click.option("--json", "as_json", is_flag=True, help="One JSON list on stdout instead of a table.")
def models(as_json):
    """List the registered models: name, whether trained weights exist, their accuracy.

    The registry is weights/registry.json, or $IHN_WEIGHTS_DIR/registry.json when set.
    A model without weights cannot be used with --model yet (train it, or pass --weights FILE).
    """
    from ..weights import list_models

    rows = [
        {
            "name": name,
            "trained": bool(entry.get("file")),
            "accuracy": entry.get("accuracy") or {},
            "description": entry.get("description") or "",
        }
        for name, entry in list_models().items()
    ]
    if as_json:
        echo_json(rows)
        return
    table = [("NAME", "TRAINED", "ACCURACY", "DESCRIPTION")]
    table += [(r["name"], "yes" if r["trained"] else "no", _accuracy(r["accuracy"]), r["description"]) for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(3)]
    for row in table:
        click.echo(("  ".join(cell.ljust(w) for cell, w in zip(row, widths)) + "  " + row[3]).rstrip())


def _accuracy(acc: dict) -> str:
    """``{"val_mace": 1.234, ...}`` -> ``"val_mace=1.23, ..."``; ``"-"`` when there is none."""
    if not acc:
        return "-"
    return ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in acc.items())
