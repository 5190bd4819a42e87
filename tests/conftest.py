"""Shared fixtures."""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import hypothesis.configuration
import pytest


@pytest.fixture(autouse=True, scope="session")
def _cpu_without_native_bf16():
    """The library sees this machine as it is, but for a CPU without native bf16 (``--precision auto``
    resolves to fp32), so that every test sees the same precision on every machine (module-scoped
    fixtures included); tests of the choice hand their own :class:`ihn_cli.host.Host`.
    Subprocesses see the real machine."""
    from ihn_cli import host

    real = host.Host.probe()
    pinned = real.with_(cpu_flags=None if real.cpu_flags is None else real.cpu_flags - set(host.BF16_FLAGS))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(host, "detect", lambda: pinned)
        yield


ROOT = Path(__file__).resolve().parent.parent
# Made by the tools that run the tests, not by the tests.
_TOOLING = {".pytest_cache", ".venv", "__pycache__", ".git"}
# Taken when pytest loads this file, before any test module is collected.
_BEFORE = {p.name for p in ROOT.iterdir()}

# Hypothesis keeps caches in ./.hypothesis: a temporary folder instead, removed at exit.
_HYPOTHESIS_HOME = tempfile.mkdtemp(prefix="ihn-hypothesis-")
atexit.register(shutil.rmtree, _HYPOTHESIS_HOME, ignore_errors=True)
hypothesis.configuration.set_hypothesis_home_dir(_HYPOTHESIS_HOME)

# The onnx engine keeps graphs optimised for this machine (ihn_cli.ort_cache): in a temporary
# folder too (subprocesses inherit it), removed at exit.
_ORT_CACHE = tempfile.mkdtemp(prefix="ihn-ort-cache-")
atexit.register(shutil.rmtree, _ORT_CACHE, ignore_errors=True)
os.environ["IHN_CACHE_DIR"] = _ORT_CACHE


@pytest.fixture(autouse=True, scope="session")
def _leaves_nothing_in_the_clone():
    """The tests write under ``tmp_path`` only: a new entry at the top of the repository (``runs/``
    from a training run without ``--out``, an output image, ``.hypothesis/``) is an error."""
    yield
    new = sorted({p.name for p in ROOT.iterdir()} - _BEFORE - _TOOLING)
    if new:
        pytest.fail(f"the tests left {', '.join(new)} in {ROOT}", pytrace=False)
