"""``--precision auto``: bf16 only where the device computes it natively (detection mocked both ways)."""

import pytest

from ihn_cli import precision as prec

AMX = "processor\t: 0\nflags\t\t: fpu sse2 avx512f avx512bw amx_bf16 amx_tile avx512_bf16\n"
AVX512_ONLY = "processor\t: 0\nflags\t\t: fpu sse2 avx512f avx512bw avx512dq avx512vl\n"
# The real reader (conftest pins the detection for the other tests; this module is imported first).
read_flags = prec.cpu_bf16_flags
ARM_BF16 = "processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\n"


def _cpuinfo(tmp_path, text):
    p = tmp_path / "cpuinfo"
    p.write_text(text)
    return str(p)


def test_cpu_flags_read_from_cpuinfo(tmp_path):
    assert read_flags(_cpuinfo(tmp_path, AMX)) == ["amx_bf16", "avx512_bf16"]
    assert read_flags(_cpuinfo(tmp_path, AVX512_ONLY)) == []
    assert read_flags(_cpuinfo(tmp_path, ARM_BF16)) == ["bf16"]
    assert read_flags(_cpuinfo(tmp_path, "processor\t: 0\n")) is None
    assert read_flags(str(tmp_path / "missing")) is None


@pytest.mark.parametrize("flags, expected", [(["amx_bf16"], "bf16"), (["avx512_bf16"], "bf16"), ([], "fp32"),
                                             (None, "fp32")])
def test_auto_on_cpu(monkeypatch, flags, expected):
    monkeypatch.setattr(prec, "cpu_bf16_flags", lambda: flags)
    choice = prec.choose("auto", "cpu")
    assert choice.precision == expected
    if flags:
        assert flags[0] in choice.reason
    elif flags is None:
        assert "cannot be read" in choice.reason
    else:
        assert "no native bf16" in choice.reason


@pytest.mark.parametrize("native, expected", [(True, "bf16"), (False, "fp32")])
def test_auto_on_cuda(monkeypatch, native, expected):
    monkeypatch.setattr(prec, "cuda_bf16_native", lambda index=None: native)
    assert prec.choose("auto", "cuda").precision == expected


def test_explicit_precision_is_kept_and_onnx_is_fp32(monkeypatch):
    monkeypatch.setattr(prec, "cpu_bf16_flags", lambda: [])
    assert prec.choose("bf16", "cpu") == prec.Choice("bf16", "asked for")
    assert prec.choose("fp32", "cpu") == prec.Choice("fp32", "asked for")
    monkeypatch.setattr(prec, "cpu_bf16_flags", lambda: ["amx_bf16"])
    assert prec.choose("auto", "cpu", engine="onnx").precision == "fp32"
    with pytest.raises(ValueError):
        prec.choose("fp16", "cpu")


@pytest.mark.parametrize("flags, expected", [(["amx_bf16"], "bf16"), ([], "fp32")])
def test_aligner_resolves_auto(monkeypatch, flags, expected):
    from ihn_cli.api import Aligner
    from ihn_cli.model import PRESETS, build_model

    monkeypatch.setattr(prec, "cpu_bf16_flags", lambda: flags)
    config = {**PRESETS["ihn-1s"], "dim": 16, "n1": 16}
    al = Aligner(build_model(config), config, device="cpu")
    assert al.precision == expected
    assert al.precision_reason == prec.choose("auto", "cpu").reason
