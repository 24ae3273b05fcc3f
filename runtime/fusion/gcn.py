"""Graph convolution on dense, pre-normalised adjacency matrices (paper eq. 4)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class NormalisedGCNConv(nn.Module):
    """The GCN layer of Kipf & Welling (2017), eq. 4 of the paper, on dense padded graphs:

    .. math::
        X' = \\hat{A} X W + b, \\qquad \\hat{A} = D^{-1/2}(A + I)D^{-1/2},

    i.e. :math:`x'_v = \\sum_{u \\in \\mathcal{N}(v) \\cup \\{v\\}} \\frac{1}{\\sqrt{D(v)}\\sqrt{D(u)}} W^\\top x_u`.

    Unlike PyG's `torch_geometric.nn.DenseGCNConv` (whose name this class does not take, its contract
    being another), the adjacency is taken already normalised (it is fixed
    per formula, see `runtime.fusion.graphs.pack_graphs`), so nothing is recomputed per call. The
    weight has the layout of PyG's dense layers, ``(in_channels, out_channels)``; PyG's `GCNConv`
    stores its transpose in ``lin.weight``.

    Args:
        in_channels: input width ``C``.
        out_channels: output width ``C'``.
        bias: add a learned bias after propagation.

    Shapes:
        x: ``(*, N, C)``, e.g. ``(B, F, N, C)`` (states x formulas) or ``(B, N, C)``;
        adj: ``(*, N, N)`` broadcastable against x's leading dims, e.g. ``(F, N, N)``;
        mask: ``(*, N)`` bool or None: the bias is added to real nodes (True) only. The rows and
        columns of padding slots in ``adj`` must be zero (`pack_graphs` makes them so); then padding
        slots output exactly zero and padding inputs never reach a real node;
        output: ``(*, N, C')``.
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.weight = nn.Parameter(torch.empty(in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Glorot-uniform weight and zero bias, as PyG's `GCNConv`."""
        bound = math.sqrt(6.0 / (self.in_channels + self.out_channels))
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def forward(self, x: Tensor, adj: Tensor, mask: Tensor | None = None) -> Tensor:
        # (A X) W and A (X W) are equal; propagate on the narrower side.
        if self.in_channels < self.out_channels:
            out = torch.matmul(torch.matmul(adj, x), self.weight)
        else:
            out = torch.matmul(adj, torch.matmul(x, self.weight))
        # `out` is a fresh matmul result (whose backward does not read it): add in place, which
        # spares a large allocation for (B, F, N, C') batches.
        if self.bias is None:
            return out
        if mask is None:
            return out.add_(self.bias)
        return out.add_(mask.unsqueeze(-1).to(out.dtype) * self.bias)  # a bias of the mask's shape, e.g. (F, N, C')

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, bias={self.bias is not None}"
