"""Graph Multiset Transformer pooling (Baek et al., 2021), paper eq. 3, 5 and 6, on dense padded graphs.

.. math::
    f(\\mathcal{G}) = h_1(q_s(h_k(g(\\mathcal{G}))))

`GraphMultisetPooling` is that composition: `GraphAttentionPooling` (:math:`h_k`, eq. 6) condenses the
nodes to ``k`` learned seeds, with keys and values from GCN layers; `SelfAttention` (:math:`q_s`) mixes
the ``k`` seeds; `AttentionPooling` (:math:`h_1`) condenses them to one vector. All three share
`MultiheadAttentionBlock`, the attention-plus-residual block of the Set Transformer (Lee et al., 2019)
that GMT builds on. Shapes use ``*`` for any leading batch dims, e.g. ``(B, F)`` (states x formulas).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from runtime.fusion.gcn import NormalisedGCNConv


class MultiheadAttentionBlock(nn.Module):
    """Multi-head attention with residual connection and row-wise feed-forward (a Set Transformer MAB):

    .. math::
        Q' = Q W^Q + b^Q, \\quad
        H = Q' + \\big\\Vert_{j=1}^{h} \\mathrm{Softmax}\\Big(\\frac{Q'_j K_j^\\top}{\\sqrt{d/h}}\\Big) V_j
        \\quad \\text{(eq. 5; the residual } I(\\cdot) \\text{ of eq. 6)}, \\quad
        \\mathrm{out} = H + \\mathrm{ReLU}(H W^O + b^O),

    with an optional layer norm after each of the two sums. ``K`` and ``V`` come in already projected:
    the owner decides how (GCN layers in eq. 6, linear maps elsewhere). ``Q_j``, ``K_j``, ``V_j`` are
    the ``j``-th slices of width ``d/h``.

    Args:
        dim: model width ``d``; must be divisible by ``heads``.
        heads: number of attention heads ``h``.
        layer_norm: apply `nn.LayerNorm` after the attention and the feed-forward sums.

    Shapes:
        query: ``(*, S, d)`` or ``(S, d)`` (learned seeds, broadcast over the batch);
        key, value: ``(*, N, d)``;
        mask: ``(*, N)`` bool or None; False entries get zero attention weight (at least one per row
        must be True);
        output: ``(*, S, d)``.
    """

    def __init__(self, dim: int, heads: int, layer_norm: bool = False) -> None:
        super().__init__()
        if dim % heads != 0:
            raise ValueError(f"dim ({dim}) must be divisible by heads ({heads})")
        self.dim = dim
        self.heads = heads
        self.lin_q = nn.Linear(dim, dim)
        self.lin_o = nn.Linear(dim, dim)
        self.norm_attn = nn.LayerNorm(dim) if layer_norm else None
        self.norm_out = nn.LayerNorm(dim) if layer_norm else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        self.lin_q.reset_parameters()
        self.lin_o.reset_parameters()
        for norm in (self.norm_attn, self.norm_out):
            if norm is not None:
                norm.reset_parameters()

    def _split(self, x: Tensor) -> Tensor:
        """``(*, L, d)`` -> ``(*, h, L, d/h)``."""
        return x.unflatten(-1, (self.heads, self.dim // self.heads)).transpose(-3, -2)

    def forward(self, query: Tensor, key: Tensor, value: Tensor, mask: Tensor | None = None) -> Tensor:
        q = self.lin_q(query)
        q_h = self._split(q * (1.0 / math.sqrt(self.dim // self.heads)))  # (*, h, S, d/h)
        # Scores are laid out keys-first, (*, h, N, S), and normalised over dim -2: on CPU a softmax
        # over a short last dim is several times slower than over a middle dim.
        scores = torch.matmul(self._split(key), q_h.transpose(-2, -1))
        if mask is not None:
            scores = scores.masked_fill(~mask[..., None, :, None], float("-inf"))
        attn = torch.matmul(scores.softmax(dim=-2).transpose(-2, -1), self._split(value))  # (*, h, S, d/h)
        out = attn.transpose(-3, -2).flatten(-2).add_(q)  # the residual I(.), in place on a fresh tensor
        if self.norm_attn is not None:
            out = self.norm_attn(out)
        out = out + F.relu(self.lin_o(out))
        if self.norm_out is not None:
            out = self.norm_out(out)
        return out


class GraphAttentionPooling(nn.Module):
    """:math:`h_k`, eq. 6: attention pooling of the nodes onto ``k`` learned seeds ``Z``, keys and values
    by GCN layers (:math:`g^K`, :math:`g^V`, eq. 4), so the pooling sees the graph structure:

    .. math::
        h_k(X) = \\mathrm{MAB}\\big(Z, \\; \\hat{A} X W^K + b^K, \\; \\hat{A} X W^V + b^V\\big).

    :math:`g^K` and :math:`g^V` are held as one `NormalisedGCNConv` of width ``2d`` whose output halves are
    the keys and the values (the same two layers, propagating :math:`\\hat{A} X` once).

    Shapes:
        x: ``(*, N, d)``; adj: ``(*, N, N)`` broadcastable (normalised, see `NormalisedGCNConv`);
        mask: ``(*, N)`` bool or None; output: ``(*, k, d)``.
    """

    def __init__(self, dim: int, num_seeds: int, heads: int, layer_norm: bool = False) -> None:
        super().__init__()
        self.seeds = nn.Parameter(torch.empty(num_seeds, dim))
        self.gcn_kv = NormalisedGCNConv(dim, 2 * dim)
        self.mab = MultiheadAttentionBlock(dim, heads, layer_norm)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.xavier_uniform_(self.seeds)
        self.gcn_kv.reset_parameters()
        self.mab.reset_parameters()

    def forward(self, x: Tensor, adj: Tensor, mask: Tensor | None = None) -> Tensor:
        key, value = self.gcn_kv(x, adj, mask).chunk(2, dim=-1)
        return self.mab(self.seeds, key, value, mask)


class SelfAttention(nn.Module):
    """:math:`q_s`: multi-head self-attention among a set, keys and values by linear maps:
    :math:`q_s(X) = \\mathrm{MAB}(X, X W^K + b^K, X W^V + b^V)`.

    Shapes: x: ``(*, S, d)``; output: ``(*, S, d)``.
    """

    def __init__(self, dim: int, heads: int, layer_norm: bool = False) -> None:
        super().__init__()
        self.lin_k = nn.Linear(dim, dim)
        self.lin_v = nn.Linear(dim, dim)
        self.mab = MultiheadAttentionBlock(dim, heads, layer_norm)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        self.lin_k.reset_parameters()
        self.lin_v.reset_parameters()
        self.mab.reset_parameters()

    def forward(self, x: Tensor) -> Tensor:
        return self.mab(x, self.lin_k(x), self.lin_v(x))


class AttentionPooling(nn.Module):
    """:math:`h_1`: attention pooling of a set onto one learned seed ``z``, keys and values by linear
    maps: :math:`h_1(X) = \\mathrm{MAB}(z, X W^K + b^K, X W^V + b^V)`.

    Shapes: x: ``(*, S, d)``; output: ``(*, d)``.
    """

    def __init__(self, dim: int, heads: int, layer_norm: bool = False) -> None:
        super().__init__()
        self.seed = nn.Parameter(torch.empty(1, dim))
        self.lin_k = nn.Linear(dim, dim)
        self.lin_v = nn.Linear(dim, dim)
        self.mab = MultiheadAttentionBlock(dim, heads, layer_norm)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.xavier_uniform_(self.seed)
        self.lin_k.reset_parameters()
        self.lin_v.reset_parameters()
        self.mab.reset_parameters()

    def forward(self, x: Tensor) -> Tensor:
        return self.mab(self.seed, self.lin_k(x), self.lin_v(x)).squeeze(-2)


class GraphMultisetPooling(nn.Module):
    """Graph Multiset Transformer pooling, eq. 3 (with eq. 5, 6):
    :math:`f(\\mathcal{G}) = h_1(q_s(h_k(X)))`, ``X`` the node representations from the message passing
    :math:`g` that precedes it. Permutation invariant in the nodes; padding slots are masked out of
    the attention softmax, so they do not change the result.

    Args:
        dim: node width ``d`` (input and output); divisible by ``heads``.
        num_seeds_k: number of seeds ``k`` of :math:`h_k`.
        heads: attention heads of every block.
        layer_norm: layer norms inside the attention blocks (off by default, as in GMT's default).

    Shapes:
        x: ``(*, N, d)``, e.g. ``(B, F, N, d)``; adj: ``(*, N, N)`` broadcastable, e.g. ``(F, N, N)``;
        mask: ``(*, N)`` bool broadcastable, e.g. ``(F, N)``, or None; output: ``(*, d)``, e.g. ``(B, F, d)``.
    """

    def __init__(self, dim: int, num_seeds_k: int, heads: int, layer_norm: bool = False) -> None:
        super().__init__()
        if num_seeds_k < 1:
            raise ValueError(f"num_seeds_k must be >= 1, got {num_seeds_k}")
        self.dim = dim
        self.num_seeds_k = num_seeds_k
        self.heads = heads
        self.pool_k = GraphAttentionPooling(dim, num_seeds_k, heads, layer_norm)
        self.self_attn = SelfAttention(dim, heads, layer_norm)
        self.pool_1 = AttentionPooling(dim, heads, layer_norm)

    def reset_parameters(self) -> None:
        self.pool_k.reset_parameters()
        self.self_attn.reset_parameters()
        self.pool_1.reset_parameters()

    def forward(self, x: Tensor, adj: Tensor, mask: Tensor | None = None) -> Tensor:
        return self.pool_1(self.self_attn(self.pool_k(x, adj, mask)))

    def extra_repr(self) -> str:
        return f"dim={self.dim}, num_seeds_k={self.num_seeds_k}, heads={self.heads}"
