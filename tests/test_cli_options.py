"""The option names across commands: one meaning per name, one output-format option, the rarely
used knobs in --help sections, and former names that still work without being shown."""

from __future__ import annotations

import importlib
import json
import re
from collections import defaultdict

import click
import pytest
from cli_support import ihn

from ihn_cli.cli import COMMANDS


def _commands() -> dict[str, click.Command]:
    out = {}
    for name, (target, _) in COMMANDS.items():
        module, attr = target.split(":")
        out[name] = getattr(importlib.import_module(module), attr)
    return out


def _shown_names(p: click.Option) -> list[str]:
    return [*getattr(p, "shown_opts", p.opts), *p.secondary_opts]


def _meaning(p: click.Option) -> tuple:
    """What an option takes: its type's kind (and choices), how many values, flag or not, the metavar."""
    choices = tuple(sorted(p.type.choices)) if isinstance(p.type, click.Choice) else None
    return type(p.type).__name__, choices, p.nargs, p.is_flag, p.metavar


def _shown_options():
    for cmd_name, cmd in _commands().items():
        for p in cmd.params:
            if isinstance(p, click.Option) and not p.hidden:
                yield cmd_name, p


def test_no_option_name_has_two_meanings():
    meanings = defaultdict(dict)  # option name -> {command: meaning}
    for cmd_name, p in _shown_options():
        for name in _shown_names(p):
            meanings[name][cmd_name] = _meaning(p)
    assert len(meanings) > 40  # the walk saw the commands' options
    clashes = {name: by_cmd for name, by_cmd in meanings.items() if len(set(by_cmd.values())) > 1}
    assert clashes == {}
    # The names that once had two meanings: now one each.
    assert set(meanings["--pairs"]) == {"bench", "compare"}
    assert set(meanings["--init"]) == {"align"} and set(meanings["--init-weights"]) == {"train"}
    assert set(meanings["--device"]) == {"align", "bench", "compare", "train"}
    assert set(meanings["--size"]) == {"warp", "bench"} and set(meanings["--fullres"]) == {"bench"}
    assert set(meanings["--protocol"]) == {"bench", "compare"}


def test_a_short_flag_is_always_the_same_long_option():
    longs = defaultdict(set)
    for _, p in _shown_options():
        names = _shown_names(p)
        for short in (n for n in names if not n.startswith("--")):
            longs[short] |= {n for n in names if n.startswith("--")}
    assert {k: v for k, v in longs.items() if len(v) != 1} == {}
    assert longs["-m"] == {"--model"} and longs["-k"] == {"--iters"} and longs["-o"] == {"--output"}


def test_one_output_format_option():
    formats = {cmd_name: p for cmd_name, p in _shown_options() if "--format" in p.opts}
    assert set(formats) == {"align", "bench", "compare", "models"}
    for p in formats.values():
        assert set(p.type.choices) == {"json", "text"}
    assert not [cmd_name for cmd_name, p in _shown_options() if "--json" in _shown_names(p)]


@pytest.mark.parametrize("command, section, options", [
    ("align", "Advanced", ["--iters", "--device", "--engine", "--init", "--max-side"]),
    ("align", "Many pairs", ["--batch", "--sequence", "--anchor"]),
    ("bench", "Advanced", ["--warmup", "--threads"]),
    ("compare", "Network", ["--iters", "--device"]),
    ("train", "Advanced", ["--lr", "--freeze", "--val-every"]),
])  # fmt: skip
def test_rarely_used_options_are_in_help_sections(command, section, options):
    r = ihn([command, "--help"], env={"COLUMNS": "100"})
    assert r.exit_code == 0, r.stderr
    common, rest = r.stdout.split(f"\n{section}:\n", 1)
    assert "\nOptions:\n" in common
    for opt in options:
        assert opt in rest.split("\n\n")[0], opt
        assert f"  {opt} " not in common and f", {opt} " not in common, opt


def test_former_names_work_but_are_not_shown(tmp_path):
    for command, former in (("bench", "--json"), ("compare", "--json"), ("models", "--json"),
                            ("train", "--pairs"), ("train", "--init")):
        assert not re.search(rf"(?<![\w-]){former}(?![\w-])", ihn([command, "--help"]).stdout), (command, former)
    assert json.loads(ihn(["models", "--json"]).stdout) == json.loads(ihn(["models", "--format", "json"]).stdout)
    # Each former name is parsed as the new one: the same error further on, named by the new name.
    missing = str(tmp_path / "missing")
    r = ihn(["train", "--pairs", missing, missing, "--out", str(tmp_path / "run")])
    assert r.exit_code == 3 and r.stderr == f"Error: not a directory: '{missing}'\n"
    r = ihn(["train", str(tmp_path), "--pairs", missing, missing])
    assert r.exit_code == 2 and "--pair-dirs DIR_A DIR_B, not both" in r.stderr
    r = ihn(["train", "--init", str(tmp_path)])
    assert r.exit_code == 2 and "'--init-weights'" in r.stderr and "is a directory" in r.stderr


def test_device_takes_auto_cpu_cuda_and_cuda_n():
    from ihn_cli.cli._options import DEVICE

    for value in ("auto", "cpu", "cuda", "cuda:1", "CPU"):
        assert DEVICE.convert(value, None, None) == value.lower()
    for value in ("gpu", "cuda:", "cuda:x", "cpu:0"):
        with pytest.raises(click.BadParameter, match="not auto, cpu, cuda or cuda:N"):
            DEVICE.convert(value, None, None)
    r = ihn(["align", "a.png", "b.png", "--device", "tpu"])
    assert r.exit_code == 2 and "'tpu' is not auto, cpu, cuda or cuda:N" in r.stderr


# Every command that computes takes --threads; `models` only reads the registry.
COMPUTING = {"align", "bench", "compare", "export", "stabilize", "stitch", "train", "warp"}


def test_every_command_that_computes_has_the_one_threads_option():
    from ihn_cli.cli._options import threads_option

    @threads_option
    def reference():
        pass

    [want] = reference.__click_params__
    have = {cmd_name: p for cmd_name, p in _shown_options() if p.name == "threads"}
    assert set(have) == COMPUTING and set(_commands()) - COMPUTING == {"models"}
    for cmd_name, p in have.items():
        assert (p.opts, p.help, p.callback, p.type.min, p.type.max) == (
            want.opts, want.help, want.callback, want.type.min, want.type.max), cmd_name


@pytest.fixture
def opencv_threads():
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(before + 1)  # not 1 already
    yield cv2
    cv2.setNumThreads(before)


def _stop(seen: dict, key: str):
    from ihn_cli.errors import ModelError

    def spy(*args, **kw):
        seen[key] = kw.get("threads")
        raise ModelError("stopped by the test")

    return spy


def test_threads_reach_the_engine_and_opencv_on_every_command(tmp_path, monkeypatch, opencv_threads):
    from cli_support import make_pair

    a, b = make_pair(tmp_path)
    seen = {}
    monkeypatch.setattr("ihn_cli.engine.open_engine", _stop(seen, "engine"))
    runs = {
        "align": ["align", a, b],
        "align --batch": ["align", "--batch", str(tmp_path / "pairs.txt")],
        "bench": ["bench", "--pairs", "1"],
        "compare": ["compare", str(tmp_path), "--methods", "ihn-1s"],
        "compare --protocol mosaic": ["compare", str(tmp_path), "--protocol", "mosaic"],
        "stitch": ["stitch", a, b, "-o", str(tmp_path / "m.png")],
        "stabilize": ["stabilize", str(tmp_path), "-o", str(tmp_path / "s.mp4")],
    }
    (tmp_path / "pairs.txt").write_text(f"{a}\t{b}\n")
    for what, args in runs.items():
        seen.clear()
        opencv_threads.setNumThreads(3)
        r = ihn([*args, "--threads", "1"])
        assert (r.exit_code, r.stderr.splitlines()[-1:]) == (6, ["Error: stopped by the test"]), (what, r.stderr)
        assert seen == {"engine": 1} and opencv_threads.getNumThreads() == 1, what


def test_threads_on_warp_and_export(tmp_path, monkeypatch, opencv_threads):
    import numpy as np

    from cli_support import make_pair, make_weights

    torch = pytest.importorskip("torch")

    a, _ = make_pair(tmp_path)
    (tmp_path / "H.txt").write_text(" ".join(map(str, np.eye(3).ravel())))
    r = ihn(["warp", a, "--matrix", tmp_path / "H.txt", "-o", tmp_path / "w.png", "--threads", "1"])
    assert r.exit_code == 0 and opencv_threads.getNumThreads() == 1, r.stderr
    make_weights(tmp_path / "w.pt")
    seen = {}

    def spy(*args, **kw):
        seen["torch"] = torch.get_num_threads()
        raise KeyboardInterrupt

    before = torch.get_num_threads()
    monkeypatch.setattr("ihn_cli.export.export_onnx", spy)
    try:
        r = ihn(["export", "--weights", tmp_path / "w.pt", "-o", tmp_path / "m.onnx", "--threads", "1"])
    finally:
        torch.set_num_threads(before)
    assert seen == {"torch": 1}, r.stderr
