"""``ihn align --batch --dask``: the same records as a plain batch, from a local Dask cluster."""

from __future__ import annotations

import json

import pytest
from cli_support import ihn, make_pair, make_weights

pytest.importorskip("dask.distributed", reason="the dask extra is not installed")


def _records(stdout: str) -> list:
    recs = [json.loads(line) for line in stdout.splitlines()]
    for rec in recs:
        rec.pop("elapsed_ms", None)  # a time, different in every run
    return recs


@pytest.mark.slow
def test_dask_local_gives_the_records_of_a_plain_batch(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    a, b = make_pair(tmp_path)
    w = str(tmp_path / "tiny.pt")
    make_weights(w)
    good = [f"{a}\t{b}", f"{b}\t{a}", f"{a}\t{b}\tout{{}}.png"]
    bad = ["missing.png\tb.png", "only-one-column", f"{a}\t{b}\t{a}"]
    lines = [(good + bad)[k % 6].format(k) for k in range(200)]
    text = "\n".join(lines) + "\n"
    args = ["align", "--weights", w, "--iters", 2, "--refine", "none", "--batch", "-", "--batch-size", 8]
    plain = ihn(args, input=text)
    distributed = ihn([*args, "--dask", "local"], input=text)
    assert plain.exit_code == distributed.exit_code == 1
    assert _records(distributed.stdout) == _records(plain.stdout)
    assert [r["line"] for r in _records(plain.stdout)] == list(range(1, 201))
    assert distributed.stderr == plain.stderr


def test_dask_needs_a_batch(tmp_path):
    a, b = make_pair(tmp_path)
    r = ihn(["align", a, b, "--dask", "local"])
    assert r.exit_code == 2 and "--dask needs --batch FILE" in r.stderr


@pytest.mark.slow
def test_an_unreachable_scheduler_is_one_line(tmp_path):
    a, b = make_pair(tmp_path)
    w = str(tmp_path / "tiny.pt")
    make_weights(w)
    r = ihn(["align", "--weights", w, "--batch", "-", "--dask", "tcp://127.0.0.1:9"], input=f"{a}\t{b}\n")
    assert r.exit_code == 3 and r.stderr.startswith("Error: cannot reach the Dask scheduler at 'tcp://127.0.0.1:9'")
    assert r.stderr.count("\n") == 1
