"""The text model's linear layers on a few rows: `pack_linears(module)` swaps every `nn.Linear` inside a module
for a `PackedLinear`, which computes the same product with the compiled small-row kernel
(`native/csrc/linear.cpp`) and falls back to `torch.nn.functional.linear`, its reference, wherever the kernel
does not apply (no compiled kernels, more than MAX_ROWS rows, gradients, another dtype or device).

An instruction is a handful of tokens, and BLAS reads a layer's weights at a fraction of memory speed for so few
rows (docs/DECISIONS.md, fifteenth stop); the kernel streams each weight panel once for all of them.
"""
from __future__ import annotations

import torch
from torch import nn

from .. import native

MAX_ROWS = 128  # rows (tokens of a call) up to which the kernel is used; longer inputs go to BLAS


class PackedLinear(nn.Module):
    """An `nn.Linear`'s parameters (shared, not copied) plus their panels for the small-row kernel.

    forward(x: (..., in_features) float32) -> (..., out_features): x W^T + b.
    """

    def __init__(self, linear: nn.Linear):
        super().__init__()
        self.in_features, self.out_features = linear.in_features, linear.out_features
        self.weight, self.bias = linear.weight, linear.bias
        self._panels: torch.Tensor | None = None
        self._panels_of: tuple | None = None  # (weight version, data pointer) the panels were packed from

    def _packed(self, kern) -> torch.Tensor:
        key = (self.weight._version, self.weight.data_ptr())
        if self._panels is None or self._panels_of != key:  # weights replaced or edited in place: repack
            with torch.no_grad():
                self._panels = kern.pack_linear_weight(self.weight.detach())
            self._panels_of = key
        return self._panels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rows = x.numel() // max(self.in_features, 1)
        kern = native.kernels() if rows <= MAX_ROWS else None
        if (kern is None or x.dtype != torch.float32 or x.device.type != "cpu" or self.weight.dtype != torch.float32
                or (torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad))):
            return nn.functional.linear(x, self.weight, self.bias)
        bias = self.bias.detach() if self.bias is not None else torch.empty(0)
        y = kern.packed_linear(x.reshape(rows, self.in_features), self._packed(kern), bias, self.out_features)
        return y.view(*x.shape[:-1], self.out_features)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, bias={self.bias is not None}"


def pack_linears(module: nn.Module) -> int:
    """Replace every `nn.Linear` below `module` (in place) by a `PackedLinear`; returns how many were replaced."""
    count = 0
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if type(child) is nn.Linear:
                setattr(parent, name, PackedLinear(child))
                count += 1
    return count
