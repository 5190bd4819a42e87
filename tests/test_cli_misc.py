"""The ``ihn`` group: cheap start-up, the command registry, --version, ``ihn models``, the error edge."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from cli_support import H, W, ihn, make_pair, make_weights, read_rgb, tiny_config

from ihn_cli import __version__
from ihn_cli.cli import COMMANDS


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)


def test_help_imports_no_torch_no_cv2_no_api():
    code = (
        "import sys\n"
        "from ihn_cli.cli import main\n"
        "for args in (['--help'], ['--version'], ['align', '--help'], ['warp', '--help'], ['models', '--help']):\n"
        "    try:\n"
        "        main(args)\n"
        "    except SystemExit as e:\n"
        "        assert e.code == 0, (args, e.code)\n"
        "heavy = sorted(m for m in ('torch', 'cv2', 'ihn_cli.api', 'ihn_cli.model') if m in sys.modules)\n"
        "print('HEAVY', heavy)\n"
    )
    p = _python(code)
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines()[-1] == "HEAVY []"


def test_help_lists_every_registered_command_with_its_short_help():
    r = ihn(["--help"])
    assert r.exit_code == 0
    listed = r.stdout.split("Commands:\n", 1)[1].splitlines()
    assert [line.split()[0] for line in listed] == sorted(COMMANDS)
    for name, (_, short) in COMMANDS.items():
        assert any(line.split(None, 1) == [name, short] for line in listed), name


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_registered_command_loads_and_has_help(name):
    r = ihn([name, "--help"])
    assert r.exit_code == 0, r.stderr
    assert r.stdout.startswith(f"Usage: main {name} ") or r.stdout.startswith(f"Usage: ihn {name} ")


def test_version_and_python_m():
    r = ihn(["--version"])
    assert (r.exit_code, r.stdout) == (0, f"ihn {__version__}\n")
    p = subprocess.run([sys.executable, "-m", "ihn_cli", "--version"], capture_output=True, text=True, timeout=60)
    assert (p.returncode, p.stdout) == (0, f"ihn {__version__}\n")


def test_unknown_command_is_a_usage_error():
    r = ihn(["nope"])
    assert r.exit_code == 2
    assert "No such command 'nope'" in r.stderr


# ----------------------------------------------------------------------------------------------
# models, and --model against a private registry


@pytest.fixture()
def registry(tmp_path, monkeypatch):
    """IHN_WEIGHTS_DIR = a registry with a trained 'tiny-1s' (its real sha256) and an untrained 'ihn-2s'."""
    from ihn_cli.weights import register

    monkeypatch.setenv("IHN_WEIGHTS_DIR", str(tmp_path / "weights"))
    monkeypatch.chdir(tmp_path)
    sha = make_weights(tmp_path / "weights" / "tiny-1s.pt")
    register(
        "tiny-1s", file="tiny-1s.pt", sha256=sha, config=tiny_config("ihn-1s"),
        accuracy={"val_mace_px": 12.3456, "pairs": 240}, description="a tiny random model",
    )  # fmt: skip
    register("ihn-2s", file=None, sha256=None, config=tiny_config("ihn-2s"))
    return tmp_path


def test_models_table_and_json(registry):
    r = ihn(["models"])
    assert r.exit_code == 0, r.stderr
    assert r.stdout == (
        "NAME     SCALES  TRAINED  VAL MACE\n"
        "tiny-1s  1       yes      12.35 px\n"
        "ihn-2s   2       no       -\n"
    )
    r = ihn(["models", "--format", "json"])
    rows = json.loads(r.stdout)
    assert [{k: row[k] for k in ("name", "scales", "mask", "trained", "file", "accuracy", "description")}
            for row in rows] == [
        {"name": "tiny-1s", "scales": 1, "mask": False, "trained": True, "file": "tiny-1s.pt",
         "accuracy": {"val_mace_px": 12.3456, "pairs": 240}, "description": "a tiny random model"},
        {"name": "ihn-2s", "scales": 2, "mask": False, "trained": False, "file": None, "accuracy": {},
         "description": ""},
    ]  # fmt: skip
    assert rows[0]["config"] == tiny_config("ihn-1s") and len(rows[0]["sha256"]) == 64
    assert rows[1]["sha256"] is None and rows[1]["provenance"] == {}


def test_models_marks_the_figure_of_a_masked_model(registry):
    from ihn_cli.weights import register

    register("tiny-mov", file=None, sha256=None, config=tiny_config("ihn-mov-1s"), accuracy={"val_mace_px": 0.7166})
    r = ihn(["models"])
    assert r.exit_code == 0, r.stderr
    assert r.stdout.splitlines()[-1] == "tiny-mov  1       no       0.72 px with moving objects"


def test_models_lines_of_the_shipped_registry_are_short():
    r = ihn(["models"])
    assert r.exit_code == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].split() == ["NAME", "SCALES", "TRAINED", "VAL", "MACE"]
    assert len(lines) >= 2 and max(map(len, lines)) <= 80


def test_model_by_name_unknown_and_untrained(registry):
    a, b = make_pair(registry)
    r = ihn(["align", a, b, "--model", "tiny-1s", "--iters", 1])
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["model"] == "tiny-1s"

    r = ihn(["align", a, b, "--model", "foo"])
    assert r.exit_code == 6
    assert r.stderr == "Error: unknown model 'foo' (known: tiny-1s, ihn-2s)\n"

    r = ihn(["align", a, b, "--model", "ihn-2s"])
    assert r.exit_code == 6
    assert r.stderr == (
        "Error: no trained weights for 'ihn-2s' yet (train it with `ihn train`, or pass --weights FILE; trained: tiny-1s)\n"
    )


def test_missing_registry_is_a_weights_error(tmp_path, monkeypatch):
    monkeypatch.setenv("IHN_WEIGHTS_DIR", str(tmp_path))
    r = ihn(["models"])
    assert r.exit_code == 7
    assert r.stderr == (
        f"Error: model registry '{tmp_path / 'registry.json'}' not found (set IHN_WEIGHTS_DIR to a folder with registry.json)\n"
    )


# ----------------------------------------------------------------------------------------------
# the error edge


def test_unexpected_exception_is_one_line_exit_1(monkeypatch):
    import ihn_cli.weights

    def boom():
        raise RuntimeError("something broke\n  on two lines")

    monkeypatch.setattr(ihn_cli.weights, "list_models", boom)
    monkeypatch.delenv("IHN_DEBUG", raising=False)
    r = ihn(["models"])
    assert r.exit_code == 1
    assert r.stderr == "Error: unexpected RuntimeError: something broke on two lines (set IHN_DEBUG=1 for a traceback)\n"

    r = ihn(["models"], env={"IHN_DEBUG": "1"})  # re-raised: Python would print the traceback
    assert r.exit_code == 1
    assert isinstance(r.exception, RuntimeError)


# ----------------------------------------------------------------------------------------------
# a reader that goes away: `ihn ... | head -1`

# A command with far more output than a pipe buffers (64 KiB), run through the real group.
_CHATTY = """
import click
from ihn_cli.cli import main

@main.command("chatty")
@click.option("--how", type=click.Choice(["echo", "print"]))
def chatty(how):
    for i in range(200_000):
        if how == "echo":
            click.echo(f"line {i}")  # flushes each line
        else:
            print(f"line {i}")  # block-buffered: some is still unwritten when the command returns

main()
"""


@pytest.mark.parametrize("how", ["echo", "print"])
def test_closed_pipe_ends_quietly_with_141(how):
    p = subprocess.Popen(
        [sys.executable, "-c", _CHATTY, "chatty", "--how", how],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    first = p.stdout.readline()
    p.stdout.close()  # like `head -1` exiting
    _, err = p.communicate(timeout=60)
    assert first == "line 0\n"
    assert (p.returncode, err) == (141, "")


def test_models_json_into_a_closed_pipe():
    # `ihn models --format json | head -c 0`: the reader is gone before the command writes.
    p = subprocess.Popen([sys.executable, "-m", "ihn_cli", "models", "--format", "json"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)  # fmt: skip
    p.stdout.close()
    _, err = p.communicate(timeout=60)
    assert (p.returncode, err) == (141, "")


def test_broken_pipe_in_process_is_quiet(monkeypatch):
    import ihn_cli.weights

    def gone():
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(ihn_cli.weights, "list_models", gone)
    r = ihn(["models"])
    assert (r.exit_code, r.stdout, r.stderr) == (141, "", "")


# The console entry point skips the interpreter's teardown after align & co (cli.run): the output
# must still be complete, the exit status kept, and IHN_NO_QUICK_EXIT=1 must give the same.
_RUN = "from ihn_cli.cli import run; run()"


def _run_cli(args, quick: bool, tmp_path):
    env = dict(os.environ, IHN_NO_QUICK_EXIT="0" if quick else "1")
    return subprocess.run([sys.executable, "-c", _RUN, *args], capture_output=True, text=True, timeout=120,
                          env=env, cwd=tmp_path)  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("quick", [True, False])
def test_align_through_the_entry_point_writes_everything_and_keeps_the_status(tmp_path, quick):
    a, b = make_pair(tmp_path)
    make_weights(tmp_path / "w.pt")
    # fp32 asked for: the subprocess sees the real CPU, where --precision auto may pick bf16. The
    # network's answer alone: a random network's answer leaves the refinement's choice to feature
    # starts, whose MAGSAC++ on this nearly flat pair is not the same from one process to the next.
    ok = _run_cli(["align", a, b, "--weights", "w.pt", "--precision", "fp32", "--refine", "none", "-o", "warped.png"],
                  quick, tmp_path)
    assert ok.returncode == 0, ok.stderr
    record = json.loads(ok.stdout)
    assert record["outputs"]["warped"].endswith("warped.png") and (tmp_path / "warped.png").is_file()
    assert read_rgb(tmp_path / "warped.png").shape == (H, W, 3)
    inproc = ihn(["align", a, b, "--weights", str(tmp_path / "w.pt"), "--precision", "fp32", "--refine", "none"])
    assert record["homography"] == json.loads(inproc.stdout)["homography"]
    bad = _run_cli(["align", a, "missing.png", "--weights", "w.pt"], quick, tmp_path)
    assert (bad.returncode, bad.stdout) == (3, "")
    assert bad.stderr.startswith("Error: image not found: 'missing.png'")


@pytest.mark.slow
@pytest.mark.parametrize("quick", [True, False])
def test_onnx_align_through_the_entry_point_gives_the_in_process_answer(tmp_path, quick):
    from ihn_cli.weights import resolve_onnx

    if resolve_onnx("ihn-1s") is None:
        pytest.skip("no shipped ONNX graph for ihn-1s")
    a, b = make_pair(tmp_path)
    r = _run_cli(["align", a, b, "--engine", "onnx", "--overlay", "o.png"], quick, tmp_path)
    assert r.returncode == 0, r.stderr
    record = json.loads(r.stdout)
    assert record["engine"] == "onnx" and (tmp_path / "o.png").is_file()
    inproc = ihn(["align", a, b, "--engine", "onnx"])
    assert record["homography"] == json.loads(inproc.stdout)["homography"]


def test_gc_paused_restores_the_collector_and_freezes_what_was_made():
    import gc

    from ihn_cli.runtime import gc_paused

    frozen = gc.get_freeze_count()
    assert gc.isenabled()
    with gc_paused():
        assert not gc.isenabled()
        made = [[] for _ in range(100)]
    assert gc.isenabled() and gc.get_freeze_count() >= frozen + len(made)
    gc.unfreeze()  # the test process's later collections see everything again
