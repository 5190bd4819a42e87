"""``ihn models``: the model registry (reads ``registry.json`` only; no torch)."""

from __future__ import annotations

import click

from ._options import echo_json, format_option

__all__ = ["models"]


@click.command()
@format_option("text", text_help="a table", json_help="everything the registry records, as one JSON list")
def models(fmt):
    """List the registered models: name, scales, whether trained weights exist, their accuracy.

    The accuracy is the validation MACE of one network pass (for models with an inlier mask, on
    pairs with moving objects); --format json adds the configuration, the weights file and its sha256,
    every accuracy figure with how it was measured, and the training provenance.
    The registry is weights/registry.json, or $IHN_WEIGHTS_DIR/registry.json when set.
    A model without weights cannot be used with --model (train it, or pass --weights FILE).
    """
    from ..weights import list_models

    rows = [_row(name, entry) for name, entry in list_models().items()]
    if fmt == "json":
        echo_json(rows)
        return
    table = [("NAME", "SCALES", "TRAINED", "VAL MACE")]
    table += [(r["name"], str(r["scales"] or "-"), "yes" if r["trained"] else "no", _mace(r)) for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    for row in table:
        click.echo("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())


def _row(name: str, entry: dict) -> dict:
    config = entry.get("config") or {}
    return {
        "name": name,
        "scales": config.get("scales"),
        "mask": bool(config.get("mov")),
        "trained": bool(entry.get("file")),
        "file": entry.get("file"),
        "sha256": entry.get("sha256"),
        "config": config,
        "accuracy": entry.get("accuracy") or {},
        "description": entry.get("description") or "",
        "provenance": entry.get("provenance") or {},
    }


def _mace(row: dict) -> str:
    """``"0.51 px"`` from the registry's ``val_mace_px``; ``"-"`` when it has none.

    A model with an inlier mask records it on pairs with moving objects, the pairs it is made for.
    """
    mace = row["accuracy"].get("val_mace_px")
    if not isinstance(mace, (int, float)):
        return "-"
    return f"{mace:.2f} px" + (" with moving objects" if row["mask"] else "")
