"""Convolutions with weights reordered once for oneDNN (CPU inference).

``F.conv2d`` on CPU hands oneDNN a plain weight tensor, which it reorders into its blocked layout
on every call. For IHN's many small convolutions (the GMA's 16x16 .. 2x2 maps, six times per pair)
that reorder is a large share of the call (docs/benchmarks.md). :func:`pack_convolutions` reorders
each weight once and calls oneDNN's convolution on it directly. Inference only (no autograd through
the reordered weight); the results equal ``F.conv2d``'s (tested).

oneDNN reorders bf16 weights only on CPUs with AVX512-BW/VL/DQ or AVX-NE-CONVERT: elsewhere (an
AVX2-only CPU) a bf16 convolution stays ``F.conv2d`` (:func:`reorder_supported`, probed once per dtype).
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["PackedConv2d", "pack_convolutions", "packing_available", "reorder_supported"]


def packing_available() -> bool:
    """Whether this torch build has the oneDNN ops :class:`PackedConv2d` calls."""
    return (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
            and hasattr(torch._C._nn, "mkldnn_reorder_conv2d_weight"))


@functools.lru_cache(maxsize=None)
def reorder_supported(dtype: torch.dtype) -> bool:
    """Whether oneDNN reorders and runs a ``dtype`` convolution on this CPU (tried once on a tiny
    one; bf16 needs AVX512-BW/VL/DQ or AVX-NE-CONVERT)."""
    if not packing_available():
        return False
    try:
        conv = PackedConv2d(nn.Conv2d(2, 2, 1).to(dtype))
        with torch.inference_mode():
            conv._pack([1, 2, 2, 2])
            conv._packed_conv(torch.zeros(1, 2, 2, 2, dtype=dtype))
        return True
    except RuntimeError:
        return False


class PackedConv2d(nn.Module):
    """An ``nn.Conv2d``'s maths on a weight reordered for oneDNN when first called.

    Keeps the original ``weight`` and ``bias`` (shared, so ``state_dict`` and dtype checks see the
    same tensors). The reorder is chosen for the first input's shape; other shapes give the same
    results. Falls back to ``F.conv2d`` under autograd, off the CPU, or where oneDNN cannot reorder
    the weight's dtype on this CPU (:func:`reorder_supported`).
    """

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        self.weight, self.bias = conv.weight, conv.bias
        self.stride, self.padding, self.dilation = list(conv.stride), list(conv.padding), list(conv.dilation)
        self.groups = conv.groups
        self._packed = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (x.device.type != "cpu" or x.dtype != self.weight.dtype or (torch.is_grad_enabled() and x.requires_grad)
                or not reorder_supported(x.dtype)):
            return F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        if self._packed is None:
            self._pack(list(x.shape))
        return self._packed_conv(x)

    def _pack(self, shape: list[int]) -> None:
        self._packed = torch._C._nn.mkldnn_reorder_conv2d_weight(
            self.weight.detach().to_mkldnn(), self.padding, self.stride, self.dilation, self.groups, shape)

    def _packed_conv(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.mkldnn._convolution_pointwise(
            x, self._packed, self.bias, self.padding, self.stride, self.dilation, self.groups, "none", [], "")


def pack_convolutions(model: nn.Module) -> nn.Module:
    """Replace, in place, every zero-padded ``nn.Conv2d`` of ``model`` by a :class:`PackedConv2d`.

    For a CPU model used for inference only (the weights must not change afterwards). Returns
    ``model``; unchanged where oneDNN cannot reorder the model's dtype here (:func:`reorder_supported`).
    """
    dtypes = {p.dtype for p in model.parameters() if p.is_floating_point()}
    if not dtypes or not all(reorder_supported(d) for d in dtypes):
        return model
    for parent in list(model.modules()):
        for name, child in list(parent.named_children()):
            if type(child) is nn.Conv2d and child.padding_mode == "zeros" and isinstance(child.padding, tuple):
                setattr(parent, name, PackedConv2d(child))
    return model
