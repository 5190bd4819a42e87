"""The network: shapes, parameter counts (paper Table 3), correlation lookup, iteration wiring."""

import numpy as np
import pytest
import torch

from ihn_cli import geometry as geo
from ihn_cli.model import PRESETS, build_model
from ihn_cli.model.corr import BandCorrVolume, CorrVolume
from ihn_cli.model.ihn import warp_by_H
from oracles import band_regions_reference, lookup_reference


def n_params(m):
    return sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize("name,lo,hi", [("ihn-1s", 1.25e6, 1.40e6), ("ihn-2s", 1.65e6, 1.80e6)])
def test_parameter_counts_agree_with_paper(name, lo, hi):
    # Paper, Table 3: 1.3 M (1 scale) and 1.7 M (2 scales), feature extractor included.
    assert lo <= n_params(build_model(PRESETS[name])) <= hi


def test_unknown_config_key_refused():
    with pytest.raises(ValueError, match="unknown config keys"):
        build_model({**PRESETS["ihn-1s"], "depth": 3})


def test_encoder_resolutions():
    m = build_model(PRESETS["ihn-2s"])
    fq, fh = m.encoder(torch.rand(1, 3, 128, 128), half=True)
    assert fq.shape == (1, 256, 32, 32) and fh.shape == (1, 256, 64, 64)


@pytest.mark.parametrize("name", list(PRESETS))
def test_forward_outputs(name):
    torch.manual_seed(0)
    m = build_model(PRESETS[name]).eval()
    s, t = torch.rand(2, 3, 128, 128), torch.rand(2, 3, 128, 128)
    with torch.inference_mode():
        out = m(s, t, iters=3)
    scales = PRESETS[name]["scales"]
    assert out["H"].shape == (2, 3, 3) and out["disp"].shape == (2, 4, 2)
    assert len(out["disps"]) == 3 * scales and out["scale_iters"] == [3] * scales
    np.testing.assert_allclose(geo.H_to_disp(out["H"], 128, 128).numpy(), out["disp"].numpy(), atol=1e-3)
    if PRESETS[name]["mov"]:
        size = 32 if scales == 1 else 64
        assert out["mask"].shape == (2, 1, size, size)
        assert float(out["mask"].min()) >= 0 and float(out["mask"].max()) <= 1
    else:
        assert out["mask"] is None


def test_two_scale_model_can_run_one_scale():
    m = build_model(PRESETS["ihn-2s"]).eval()
    with torch.inference_mode():
        out = m(torch.rand(1, 3, 128, 128), torch.rand(1, 3, 128, 128), iters=2, scales=1)
    assert len(out["disps"]) == 2


def test_corr_lookup_against_direct_indexing():
    torch.manual_seed(0)
    fs, ft = torch.randn(1, 8, 8, 8), torch.randn(1, 8, 8, 8)
    corr = CorrVolume(fs, ft, radius=1)
    full = torch.relu(torch.einsum("dij,dkl->ijkl", fs[0], ft[0]) / 8**0.5)
    coords = torch.zeros(1, 2, 8, 8)
    coords[0, 0], coords[0, 1] = 3.0, 4.0  # every source pixel looks at target (x=3, y=4)
    win = corr.lookup(coords)  # (1, 2*9, 8, 8)
    # Level 0, offset (dx, dy) = (1, -1) is window index (dy+1)*3 + (dx+1) = 2.
    assert torch.allclose(win[0, 2, 5, 6], full[5, 6, 3, 4])  # target row y=3, col x=4
    # Fractional position: bilinear between neighbours.
    coords[0, 0] = 3.25
    win = corr.lookup(coords)
    want = 0.75 * full[2, 2, 4, 3] + 0.25 * full[2, 2, 4, 4]
    assert torch.allclose(win[0, 4, 2, 2], want, atol=1e-6)
    # Level 1 (pooled by 2): target (3, 4) at level 0 is (1.25, 1.75) there.
    pooled = torch.nn.functional.avg_pool2d(full[2, 2][None, None], 2)[0, 0]
    coords[0, 0] = 3.0
    win = corr.lookup(coords)
    fx, fy = 0.25, 0.75
    want = ((1 - fx) * (1 - fy) * pooled[1, 1] + fx * (1 - fy) * pooled[1, 2]
            + (1 - fx) * fy * pooled[2, 1] + fx * fy * pooled[2, 2])
    assert torch.allclose(win[0, 9 + 4, 2, 2], want, atol=1e-6)
    # Out of the target: zero.
    coords[0, 0] = -5.0
    assert float(corr.lookup(coords)[0, :9].abs().max()) == 0.0


def test_warp_by_H_direction():
    img = torch.zeros(1, 1, 32, 32)
    img[0, 0, 10, 20] = 1.0  # target pixel (x=20, y=10)
    H = torch.tensor([[[1.0, 0, 4], [0, 1, -2], [0, 0, 1]]])  # source (16, 12) -> target (20, 10)
    out = warp_by_H(img, H)
    assert float(out[0, 0, 12, 16]) == pytest.approx(1.0)


def test_iterations_accumulate_displacements():
    """D^{k+1} = D^k + dD^k with D^0 = 0: a GMA that always answers dD = 1 gives D^k = k."""
    m = build_model(PRESETS["ihn-1s"]).eval()

    def fake_gma(x):
        return torch.ones(x.shape[0], 4, 2), None

    m.est1.gma.forward = fake_gma
    with torch.inference_mode():
        out = m(torch.rand(1, 3, 128, 128), torch.rand(1, 3, 128, 128), iters=4)
    for k, d in enumerate(out["disps"], start=1):
        assert torch.allclose(d, torch.full((1, 4, 2), float(k)))


def test_bf16_autocast_runs_and_stays_close():
    torch.manual_seed(0)
    m = build_model(PRESETS["ihn-1s"]).eval()
    s, t = torch.rand(1, 3, 128, 128), torch.rand(1, 3, 128, 128)
    with torch.inference_mode():
        ref = m(s, t, iters=2)["disp"]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = m(s, t, iters=2)["disp"]
    assert low.dtype == torch.float32
    assert float((low - ref).abs().max()) < 0.5


def test_fast_lookup_equals_grid_sample_reference():
    torch.manual_seed(1)
    fs, ft = torch.randn(2, 16, 16, 16), torch.randn(2, 16, 16, 16)
    corr = CorrVolume(fs, ft, radius=4)
    coords = torch.rand(2, 2, 16, 16) * 30 - 7  # partly outside the target
    fast, ref = corr.lookup(coords), lookup_reference(corr, coords)
    assert fast.shape == ref.shape == (2, 162, 16, 16)
    assert torch.allclose(fast, ref, atol=1e-5)


def _grid(B, H, W):
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    return torch.stack([xs, ys]).float()[None].expand(B, -1, -1, -1)


def test_fast_lookup_gradient_equals_reference_gradient():
    # The lookups share one gradient buffer (model.corr.Level); autograd's own path is the oracle.
    torch.manual_seed(2)
    fs = torch.randn(2, 8, 10, 12, requires_grad=True)
    ft = torch.randn(2, 8, 10, 12, requires_grad=True)
    coords = [_grid(2, 10, 12) + torch.randn(2, 2, 10, 12) * 3 for _ in range(3)]
    w = torch.randn(2, 162, 10, 12)

    def grads(fast):
        v = CorrVolume(fs, ft, radius=4)
        look = v.lookup if fast else (lambda c: lookup_reference(v, c))
        loss = sum((look(c) * w).sum() * (k + 1) for k, c in enumerate(coords))
        return torch.autograd.grad(loss, [fs, ft])

    for a, b in zip(grads(True), grads(False)):
        assert a.abs().max() > 0.1 and torch.allclose(a, b, atol=1e-4)


@pytest.mark.parametrize("shape", [(2, 24, 24), (1, 20, 28)])
def test_band_volume_equals_all_pairs_inside_the_band(shape):
    B, H, W = shape
    torch.manual_seed(3)
    fs = torch.randn(B, 16, H, W, requires_grad=True)
    ft = torch.randn(B, 16, H, W, requires_grad=True)
    near = [_grid(B, H, W) + torch.empty(B, 2, H, W).uniform_(-6, 4) for _ in range(2)]
    w = torch.randn(B, 162, H, W)
    full, band = CorrVolume(fs, ft, 4), BandCorrVolume(fs, ft, 4, margin=16, tile=8)
    for c in near:
        assert torch.allclose(band.lookup(c), full.lookup(c), atol=1e-5)
    gf = torch.autograd.grad(sum((full.lookup(c) * w).sum() for c in near), [fs, ft])
    gb = torch.autograd.grad(sum((band.lookup(c) * w).sum() for c in near), [fs, ft])
    for a, b in zip(gf, gb):
        assert torch.allclose(a, b, atol=1e-4)
    # Far outside the band the windows differ (read as zero), which is the point of the band.
    fs, ft = torch.randn(1, 16, 16, 48), torch.randn(1, 16, 16, 48)
    far = _grid(1, 16, 48) - torch.tensor([10.0, 0.0]).view(1, 2, 1, 1)
    a, b = BandCorrVolume(fs, ft, 4, margin=16, tile=8).lookup(far), CorrVolume(fs, ft, 4).lookup(far)
    assert not torch.allclose(a, b, atol=1e-3)


@pytest.mark.parametrize("shape,margin", [((2, 16, 24, 24), 16), ((1, 8, 20, 28), 16), ((3, 8, 13, 9), 8),
                                          pytest.param((1, 8, 64, 64), 16, marks=pytest.mark.slow)])
def test_band_levels_equal_the_reference_build(shape, margin):
    from ihn_cli.model.corr import band_levels, pool2, ringed

    torch.manual_seed(5)
    fs, ft = torch.randn(*shape, requires_grad=True), torch.randn(*shape, requires_grad=True)
    ref = band_regions_reference(fs, ft, margin, 8)
    refs = [ringed(ref), ringed(pool2(ref))]
    fast = band_levels(fs, ft, margin, 8)
    for a, b in zip(fast, refs):
        assert a.shape == b.shape and a.dtype == torch.float32 and a.is_contiguous()
        assert torch.allclose(a, b, atol=1e-5)
    w = [torch.randn(r.shape) for r in refs]
    for use in ([0], [1], [0, 1]):  # either level's gradient alone, and both
        g_ref = torch.autograd.grad(sum((refs[i] * w[i]).sum() for i in use), [fs, ft], retain_graph=True)
        g_fast = torch.autograd.grad(sum((fast[i] * w[i]).sum() for i in use), [fs, ft], retain_graph=True)
        for a, b in zip(g_ref, g_fast):
            assert a.abs().max() > 0.1 and torch.allclose(a, b, atol=1e-4)
    # Under bf16 autocast both multiply in bf16 (the same products, summed in another order).
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        ref16 = ringed(band_regions_reference(fs, ft, margin, 8))
        fast16 = band_levels(fs, ft, margin, 8)[0]
    assert fast16.dtype == torch.float32
    assert torch.allclose(fast16, ref16, atol=5e-2, rtol=2e-2)
    assert (fast16 - refs[0]).abs().max() < 0.1


def test_band_volume_gradient_in_bf16_matches_the_reference_build():
    from ihn_cli.model.corr import band_levels, pool2, ringed

    torch.manual_seed(7)
    fs, ft = torch.randn(2, 16, 16, 16, requires_grad=True), torch.randn(2, 16, 16, 16, requires_grad=True)

    def loss(levels):
        g = torch.Generator().manual_seed(0)
        return sum((lv * torch.randn(lv.shape, generator=g)).sum() for lv in levels)

    def reference(fs, ft):
        r = band_regions_reference(fs, ft, 8, 8)
        return [ringed(r), ringed(pool2(r))]

    g32 = torch.autograd.grad(loss(band_levels(fs, ft, 8, 8)), [fs, ft])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        new, ref = band_levels(fs, ft, 8, 8), reference(fs, ft)
    g16, r16 = torch.autograd.grad(loss(new), [fs, ft]), torch.autograd.grad(loss(ref), [fs, ft])
    for a, b, c in zip(g32, g16, r16):
        assert b.dtype == torch.float32
        # bf16 flips a few ReLUs near zero, for both builds alike: compare means, and with the reference.
        assert (b - a).abs().mean() < 0.03 * a.abs().mean()
        assert (b - c).abs().mean() < 0.005 * a.abs().mean() and (b - c).abs().max() < 0.02 * a.abs().max()


def test_training_lookups_leave_no_reference_cycle():
    # A cycle through the autograd graph (level -> token -> node -> level) is not freed by
    # reference counting: every training step would leak its volume.
    import gc
    import weakref

    gc.disable()
    try:
        fs = torch.randn(1, 8, 8, 8, requires_grad=True)
        ft = torch.randn(1, 8, 8, 8, requires_grad=True)
        vol = CorrVolume(fs, ft, radius=4)
        watch = [weakref.ref(level) for level in vol.levels] + [weakref.ref(level.vol) for level in vol.levels]
        vol.lookup(_grid(1, 8, 8) + 0.5).sum().backward()
        assert fs.grad is not None and fs.grad.abs().sum() > 0
        del vol
        assert all(w() is None for w in watch)
    finally:
        gc.enable()


def test_lookup_into_a_buffer_equals_the_plain_lookup():
    torch.manual_seed(4)
    fs, ft = torch.randn(2, 8, 12, 12), torch.randn(2, 8, 12, 12)
    coords = _grid(2, 12, 12) + torch.randn(2, 2, 12, 12) * 3
    corr = CorrVolume(fs, ft, radius=4)
    buf = torch.full((2, 12, 12, 164), 7.0, dtype=torch.bfloat16)
    view = corr.lookup(coords, out=buf)
    assert view.shape == (2, 162, 12, 12) and view.dtype == torch.bfloat16
    assert torch.allclose(view.float(), corr.lookup(coords), atol=2e-2, rtol=1e-2)
    assert torch.all(buf[..., 162:] == 7.0)  # the channels after the windows are left alone


def test_band_volume_refuses_misaligned_margin():
    with pytest.raises(ValueError):
        BandCorrVolume(torch.randn(1, 4, 8, 8), torch.randn(1, 4, 8, 8), 4, margin=12, tile=8)


def test_instance_norm_kernels_agree():
    from ihn_cli.model.encoder import InstanceNorm

    x = torch.randn(2, 8, 16, 16).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        inference = InstanceNorm()(x)
    training = InstanceNorm()(x.clone().requires_grad_())
    ref = torch.nn.functional.instance_norm(x, eps=1e-5)
    assert torch.allclose(inference, ref, atol=1e-5) and torch.allclose(training, ref, atol=1e-5)


def _skip_without_reorder(dtype):
    from ihn_cli.model.packed import packing_available, reorder_supported

    if not packing_available():
        pytest.skip("no oneDNN in this torch build")
    if not reorder_supported(dtype):
        pytest.skip(f"oneDNN cannot reorder {dtype} weights on this CPU (bf16 needs AVX512-BW/VL/DQ or AVX-NE-CONVERT)")


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_packed_convolution_equals_conv2d(dtype):
    from ihn_cli.model.packed import PackedConv2d

    _skip_without_reorder(dtype)
    torch.manual_seed(0)
    for cin, cout, k, pad, size in [(164, 128, 3, 1, 32), (128, 2, 1, 0, 2), (3, 64, 7, 3, 20)]:
        conv = torch.nn.Conv2d(cin, cout, k, padding=pad).to(dtype)
        packed = PackedConv2d(conv)
        with torch.inference_mode():
            # Packed for the first shape, then used at other batch sizes and layouts.
            for b, cl in [(1, True), (4, True), (2, False)]:
                x = torch.randn(b, cin, size, size).to(dtype)
                x = x.contiguous(memory_format=torch.channels_last) if cl else x
                ref = torch.nn.functional.conv2d(x, conv.weight, conv.bias, padding=pad)
                tol = 1e-2 if dtype == torch.bfloat16 else 1e-4
                torch.testing.assert_close(packed(x).float(), ref.float(), rtol=tol, atol=tol)
        assert packed._packed is not None  # the packed path ran


def test_a_convolution_oneDNN_cannot_reorder_stays_conv2d(monkeypatch):
    from ihn_cli.model import packed

    monkeypatch.setattr(packed, "reorder_supported", lambda dtype: False)  # as bf16 on an AVX2-only CPU
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(8, 4, 3, padding=1)
    p = packed.PackedConv2d(conv)
    x = torch.randn(2, 8, 8, 8)
    with torch.inference_mode():
        assert torch.equal(p(x), torch.nn.functional.conv2d(x, conv.weight, conv.bias, padding=1))
    assert p._packed is None
    m = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3))
    assert type(packed.pack_convolutions(m)[0]) is torch.nn.Conv2d


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_packed_model_keeps_weights_and_outputs(dtype):
    from ihn_cli.model.packed import PackedConv2d, pack_convolutions

    _skip_without_reorder(dtype)
    torch.manual_seed(0)
    m = build_model({**PRESETS["ihn-mov-1s"], "iters": 2}).eval().to(dtype)
    keys = set(m.state_dict())
    src, tgt = torch.rand(2, 3, 128, 128).to(dtype), torch.rand(2, 3, 128, 128).to(dtype)
    with torch.inference_mode():
        ref = m(src, tgt)["disp"].float()
        pack_convolutions(m)
        out = m(src, tgt)["disp"].float()
    assert any(isinstance(x, PackedConv2d) for x in m.modules())
    assert not any(type(x) is torch.nn.Conv2d for x in m.modules())
    assert set(m.state_dict()) == keys  # the weights file format is untouched
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-3)
    # Training still works on a packed module (autograd takes the plain convolution).
    conv = next(x for x in m.modules() if isinstance(x, PackedConv2d)).float()
    x = torch.randn(1, conv.weight.shape[1], 8, 8, requires_grad=True)
    conv(x).sum().backward()
    assert x.grad is not None


@pytest.mark.parametrize("shape", [(2, 64, 32, 32), (1, 8, 7, 9)])
def test_strided_max_pool_equals_max_pool2d(shape):
    from ihn_cli.model.encoder import MaxPool2x2

    x = torch.randn(shape).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        assert torch.equal(MaxPool2x2()(x), torch.nn.functional.max_pool2d(x, 2))
