"""``--precision auto``: bf16 only where the device computes it natively, for CPUs handed in as a
:class:`ihn_cli.host.Host` (no test depends on the CPU it runs on)."""

import pytest

from ihn_cli import precision as prec
from ihn_cli.host import Host, read_cpu_flags

AMX = "processor\t: 0\nflags\t\t: fpu sse2 avx512f avx512bw amx_bf16 amx_tile avx512_bf16\n"
AVX512_ONLY = "processor\t: 0\nflags\t\t: fpu sse2 avx512f avx512bw avx512dq avx512vl\n"
ARM_BF16 = "processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\n"


def cpu(*flags):
    """A host whose CPU has ``flags``."""
    return Host(cpu_flags=frozenset(flags))


def _cpuinfo(tmp_path, text):
    p = tmp_path / "cpuinfo"
    p.write_text(text)
    return str(p)


def test_cpu_flags_read_from_cpuinfo(tmp_path):
    assert Host(cpu_flags=read_cpu_flags(_cpuinfo(tmp_path, AMX))).bf16_flags == ("amx_bf16", "avx512_bf16")
    assert Host(cpu_flags=read_cpu_flags(_cpuinfo(tmp_path, AVX512_ONLY))).bf16_flags == ()
    assert Host(cpu_flags=read_cpu_flags(_cpuinfo(tmp_path, ARM_BF16))).bf16_flags == ("bf16",)
    assert read_cpu_flags(_cpuinfo(tmp_path, "processor\t: 0\n")) is None
    assert read_cpu_flags(str(tmp_path / "missing")) is None
    probed = Host.probe(_cpuinfo(tmp_path, AVX512_ONLY))
    assert "avx512vl" in probed.cpu_flags and not probed.native_bf16


@pytest.mark.parametrize("host, expected", [(cpu("amx_bf16"), "bf16"), (cpu("avx512_bf16"), "bf16"),
                                            (cpu("avx2", "fma"), "fp32"), (Host(cpu_flags=None), "fp32")])
def test_auto_on_cpu(host, expected):
    choice = prec.choose("auto", "cpu", host=host)
    assert choice.precision == expected
    if host.native_bf16:
        assert host.bf16_flags[0] in choice.reason
    elif host.cpu_flags is None:
        assert "cannot be read" in choice.reason
    else:
        assert "no native bf16" in choice.reason


@pytest.mark.parametrize("native, expected", [(True, "bf16"), (False, "fp32")])
def test_auto_on_cuda(monkeypatch, native, expected):
    monkeypatch.setattr(prec, "cuda_bf16_native", lambda index=None: native)
    assert prec.choose("auto", "cuda").precision == expected


def test_bf16_asked_for_runs_only_where_native_and_onnx_is_fp32():
    assert prec.choose("bf16", "cpu", host=cpu("avx512_bf16")) == prec.Choice("bf16", "asked for")
    assert prec.choose("bf16", "cpu", host=cpu("avx2")) == prec.Choice(
        "fp32", "bf16 asked for, but the CPU has no native bf16 (no amx_bf16 or avx512_bf16 flag)")
    assert prec.choose("fp32", "cpu", host=cpu("amx_bf16")) == prec.Choice("fp32", "asked for")
    assert prec.choose("auto", "cpu", engine="onnx", host=cpu("amx_bf16")).precision == "fp32"
    with pytest.raises(ValueError):
        prec.choose("fp16", "cpu")


@pytest.mark.parametrize("host, expected", [(cpu("amx_bf16"), "bf16"), (cpu("avx2"), "fp32")])
def test_aligner_resolves_auto(host, expected):
    from ihn_cli.api import Aligner
    from ihn_cli.model import PRESETS, build_model

    config = {**PRESETS["ihn-1s"], "dim": 16, "n1": 16}
    al = Aligner(build_model(config), config, device="cpu", host=host)
    assert al.precision == expected
    assert al.precision_reason == prec.choose("auto", "cpu", host=host).reason
    # It runs on this CPU whatever it is told: where oneDNN cannot pack bf16 weights, plain convolutions.
    import numpy as np

    x = np.random.default_rng(0).random((1, 3, 128, 128), np.float32)
    H, _ = al.engine.run(x, x, 1, 1)
    assert H.shape == (1, 3, 3) and np.isfinite(H).all()


def test_the_tests_see_a_cpu_without_native_bf16():
    from ihn_cli import host

    assert not host.detect().native_bf16  # conftest's pinned host
    assert prec.choose("auto", "cpu").precision == "fp32"
