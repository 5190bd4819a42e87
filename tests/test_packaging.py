"""pyproject.toml's hand-written package list, and where the weights folder is found."""

from __future__ import annotations

import tomllib
from pathlib import Path

from ihn_cli import weights as W

ROOT = Path(__file__).resolve().parent.parent


def _setuptools_config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]


def test_every_package_is_listed():
    # The list is by hand (for the ihn_cli._weights mapping): a new subpackage must be added to it,
    # or wheels would silently lack it while the editable install still finds it.
    src = ROOT / "src"
    found = {".".join(init.parent.relative_to(src).parts) for init in src.rglob("__init__.py")}
    assert set(_setuptools_config()["packages"]) == found | {"ihn_cli._weights"}


def test_packaged_weights_map_onto_the_top_level_folder():
    cfg = _setuptools_config()
    assert cfg["package-dir"] == {"": "src", "ihn_cli._weights": "weights"}
    assert cfg["package-data"]["ihn_cli._weights"] == ["registry.json", "*.pt", "*.onnx"]
    assert (ROOT / "weights" / "registry.json").is_file()


def test_weights_dir_lookup(tmp_path, monkeypatch):
    monkeypatch.delenv("IHN_WEIGHTS_DIR", raising=False)
    assert W.weights_dir() == ROOT / "weights"  # a checkout: no ihn_cli/_weights next to the code
    monkeypatch.setenv("IHN_WEIGHTS_DIR", str(tmp_path))
    assert W.weights_dir() == tmp_path
    # An installed wheel: the packaged copy next to weights.py wins over whatever is two levels up.
    fake = tmp_path / "site-packages" / "ihn_cli"
    (fake / "_weights").mkdir(parents=True)
    monkeypatch.delenv("IHN_WEIGHTS_DIR")
    monkeypatch.setattr(W, "__file__", str(fake / "weights.py"))
    assert W.weights_dir() == fake / "_weights"
