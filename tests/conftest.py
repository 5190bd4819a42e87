"""Shared fixtures."""

import pytest


@pytest.fixture(autouse=True, scope="session")
def _cpu_without_native_bf16():
    """``--precision auto`` resolves as on a CPU without native bf16 (fp32), so that every test sees the
    same precision on every machine (module-scoped fixtures included); tests of the detection itself
    mock it their own way. Subprocesses see the real CPU."""
    from ihn_cli import precision

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(precision, "cpu_bf16_flags", lambda: [])
        yield
