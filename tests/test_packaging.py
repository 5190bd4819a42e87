"""pyproject.toml's hand-written package list, and where the weights folder is found."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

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
    assert cfg["package-data"]["ihn_cli._weights"] == ["registry.json", "*.onnx"]
    assert (ROOT / "weights" / "registry.json").is_file()


def test_each_shipped_model_is_one_graph_that_carries_its_weights():
    # One file a model: the registry's weights file is its fp32 graph (no .pt beside it).
    assert not list((ROOT / "weights").glob("*.pt"))
    for name, entry in W.read_registry()["models"].items():
        assert entry["file"] == entry["onnx"]["file"] == f"{name}.onnx", name
        assert entry["sha256"] == entry["onnx"]["sha256"] == entry["onnx"]["source_sha256"], name
        assert (ROOT / "weights" / entry["file"]).is_file(), name


@pytest.mark.slow
def test_the_wheel_carries_the_graphs_and_no_pt_file(tmp_path):
    import shutil
    import subprocess
    import sys
    import zipfile

    pytest.importorskip("setuptools")
    # From a copy of the sources: setuptools reuses a build/ folder left in the tree, files since removed included.
    tree = tmp_path / "tree"
    for part in ("src", "weights"):
        shutil.copytree(ROOT / part, tree / part, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for part in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / part, tree / part)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(tmp_path), str(tree)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    [wheel] = tmp_path.glob("ihn_cli-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    weights = sorted(n.rpartition("/")[2] for n in names if n.startswith("ihn_cli/_weights/"))
    assert weights == sorted(p.name for p in (ROOT / "weights").iterdir() if p.suffix in (".onnx", ".json"))
    assert not [n for n in names if n.endswith(".pt")]


def test_weights_dir_lookup(tmp_path, monkeypatch):
    monkeypatch.delenv("IHN_WEIGHTS_DIR", raising=False)
    assert W.weights_dir() == ROOT / "weights"  # a checkout: no ihn_cli/_weights next to the code
    monkeypatch.setenv("IHN_WEIGHTS_DIR", str(tmp_path))
    assert W.weights_dir() == tmp_path
    # An installed wheel: the packaged copy next to weights.py wins over whatever is two levels up.
    fake = tmp_path / "site-packages" / "ihn_cli"
    (fake / "_weights").mkdir(parents=True)
    monkeypatch.delenv("IHN_WEIGHTS_DIR")
    import ihn_cli.registry as R

    monkeypatch.setattr(R, "__file__", str(fake / "registry.py"))
    assert W.weights_dir() == fake / "_weights"


def test_the_light_install_has_no_torch_and_the_extras_name_it():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    core = {dep.split(">")[0].split("=")[0].split("<")[0] for dep in project["dependencies"]}
    assert core == {"numpy", "opencv-python-headless", "onnxruntime", "click", "rich", "pillow"}
    extras = {name: {d.split(">")[0].split("<")[0].split("=")[0] for d in deps}
              for name, deps in project["optional-dependencies"].items()}
    assert extras["torch"] == {"torch", "onnx"}  # onnx: the shipped models' weights are read from their graphs
    assert extras["train"] == {"torch", "onnx", "onnxscript"}
    assert extras["openvino"] == {"openvino"}
    assert extras["test"] >= extras["torch"] | extras["train"] | extras["openvino"] | {"pytest", "hypothesis"}


# Runs the CLI in a process where torch cannot be imported, as in a light install.
_WITHOUT_TORCH = """
import importlib.abc, sys

class NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, NoTorch())
from ihn_cli.cli import main
try:
    main(sys.argv[1:])
except SystemExit as e:
    sys.exit(e.code)
"""


def _without_torch(args, cwd):
    import os
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-c", _WITHOUT_TORCH, *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd, env=dict(os.environ, CUDA_VISIBLE_DEVICES=""))


@pytest.mark.slow
def test_without_torch_align_runs_on_onnx_and_torch_options_name_their_extra(tmp_path):
    import json

    from ihn_cli.weights import resolve_onnx

    if resolve_onnx("ihn-1s") is None:
        pytest.skip("no shipped ONNX graph for ihn-1s")
    ex = ROOT / "examples"
    src, tgt = str(ex / "coffee_src.jpg"), str(ex / "coffee_tgt.jpg")
    r = _without_torch(["align", src, tgt, "-o", "w.png"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["engine"] == "onnx" and (tmp_path / "w.png").is_file()
    (tmp_path / "pairs.txt").write_text(f"{src}\t{tgt}\n{tgt}\t{src}\n")
    r = _without_torch(["align", "--batch", "pairs.txt"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert [json.loads(line)["engine"] for line in r.stdout.splitlines()] == ["onnx", "onnx"]
    for args, extra in ((["align", src, tgt, "--engine", "torch"], "torch"),
                        (["bench", "--random-init", "--pairs", "1"], "torch"),
                        (["train", str(tmp_path), "--steps", "1"], "train"),
                        (["export", "-o", "x.onnx"], "train")):
        r = _without_torch(args, tmp_path)
        assert r.returncode == 6, (args, r.stderr)
        [line] = r.stderr.splitlines()
        assert line.startswith("Error: ") and f"pip install 'ihn-cli[{extra}]'" in line, line
