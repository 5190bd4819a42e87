"""Convolutions with weights reordered once for oneDNN (CPU inference).

``F.conv2d`` on CPU hands oneDNN a plain weight tensor, which it reorders into its blocked layout
on every call. For IHN's many small convolutions (the GMA's 16x16 .. 2x2 maps, six times per pair)
that reorder is a large share of the call (docs/benchmarks.md). :func:`pack_convolutions` reorders
each weight once and calls oneDNN's convolution on it directly. Inference only (no autograd through
the reordered weight); the results equal ``F.conv2d``'s (tested).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["PackedConv2d", "pack_convolutions", "packing_available"]


def packing_available() -> bool:
    """Whether this torch build has the oneDNN ops :class:`PackedConv2d` calls."""
    return (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
            and hasattr(torch._C._nn, "mkldnn_reorder_conv2d_weight"))


class PackedConv2d(nn.Module):
    """An ``nn.Conv2d``'s maths on a weight reordered for oneDNN when first called.

    Keeps the original ``weight`` and ``bias`` (shared, so ``state_dict`` and dtype checks see the
    same tensors). The reorder is chosen for the first input's shape; other shapes give the same
    results. Falls back to ``F.conv2d`` under autograd or off the CPU.
    """

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        self.weight, self.bias = conv.weight, conv.bias
        self.stride, self.padding, self.dilation = list(conv.stride), list(conv.padding), list(conv.dilation)
        self.groups = conv.groups
        self._packed = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type != "cpu" or x.dtype != self.weight.dtype or (torch.is_grad_enabled() and x.requires_grad):
            return F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        if self._packed is None:
            self._packed = torch._C._nn.mkldnn_reorder_conv2d_weight(
                self.weight.detach().to_mkldnn(), self.padding, self.stride, self.dilation, self.groups, list(x.shape))
        return torch.ops.mkldnn._convolution_pointwise(
            x, self._packed, self.bias, self.padding, self.stride, self.dilation, self.groups, "none", [], "")


def pack_convolutions(model: nn.Module) -> nn.Module:
    """Replace, in place, every zero-padded ``nn.Conv2d`` of ``model`` by a :class:`PackedConv2d`.

    For a CPU model used for inference only (the weights must not change afterwards). Returns
    ``model``; unchanged where :func:`packing_available` is false.
    """
    if not packing_available():
        return model
    for parent in list(model.modules()):
        for name, child in list(parent.named_children()):
            if type(child) is nn.Conv2d and child.padding_mode == "zeros" and isinstance(child.padding, tuple):
                setattr(parent, name, PackedConv2d(child))
    return model
