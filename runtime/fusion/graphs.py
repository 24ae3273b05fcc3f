"""Formula graphs (paper section 3.1) packed into dense, padded tensors for batched message passing.

The compiler lowers every formula to a small `networkx.Graph` (format: `kprlang.ir`): nodes ``0..n-1``
with ``kind`` in ``{"task", "op", "state"}`` and ``name``; the state node, when present, is the last
node and linked to every other node. The graphs of one rule set are fixed for the life of a fusion
model, so they are packed once: the symmetric-normalised adjacency of eq. 4 is precomputed per formula
and padded to the largest formula, with a node mask.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import networkx as nx
import torch
from torch import Tensor

OPERATORS: tuple[str, ...] = ("not", "and", "or", "implies", "iff")
"""The operator names of `kprlang.ir`, in the order `GraphBatch.op_index` counts them."""

KIND_PAD, KIND_TASK, KIND_OP, KIND_STATE = -1, 0, 1, 2
"""Values of `GraphBatch.kind`: a padding slot, a task leaf, an operator, the state node."""

_KINDS = {"task": KIND_TASK, "op": KIND_OP, "state": KIND_STATE}


@dataclass(frozen=True)
class GraphBatch:
    """``F`` formula graphs padded to ``N`` nodes (``N`` = the largest formula's node count).

    Attributes:
        adj: ``(F, N, N)`` float, :math:`\\hat{A} = D^{-1/2}(A + I)D^{-1/2}` per formula (eq. 4), with
            :math:`D` the degree matrix of :math:`A + I`; rows and columns of padding slots are zero.
        mask: ``(F, N)`` bool, True for real nodes.
        kind: ``(F, N)`` long, `KIND_TASK` / `KIND_OP` / `KIND_STATE`, `KIND_PAD` (-1) for padding.
        task_index: ``(F, N)`` long, index into the ``task_names`` given to `pack_graphs` for task
            leaves (0 is the main task), -1 elsewhere.
        op_index: ``(F, N)`` long, index into `OPERATORS` for operator nodes, -1 elsewhere.
    """

    adj: Tensor
    mask: Tensor
    kind: Tensor
    task_index: Tensor
    op_index: Tensor

    @property
    def num_graphs(self) -> int:
        return self.adj.shape[0]

    @property
    def num_nodes(self) -> int:
        """``N``, the padded node count."""
        return self.adj.shape[1]

    def to(self, device: torch.device | str) -> GraphBatch:
        return GraphBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


def drop_state_node(graph: nx.Graph) -> nx.Graph:
    """A copy of a formula graph without its state node (the ablation of DESIGN.md section 3).

    The state node is the last node, so the remaining nodes keep their labels ``0..n-2``.
    """
    state = [v for v, kind in graph.nodes(data="kind") if kind == "state"]
    out = graph.copy()
    out.remove_nodes_from(state)
    return out


def pack_graphs(graphs: Sequence[nx.Graph], task_names: Sequence[str]) -> GraphBatch:
    """Pack formula graphs into one padded `GraphBatch`.

    Args:
        graphs: ``F`` formula graphs in the `kprlang.ir` format.
        task_names: ``task_names[0]`` is the main task, the rest are the auxiliary tasks (in the order
            their action distributions are fed to the fusion model); ``task_index`` indexes this list.

    Raises:
        ValueError: no graphs; nodes that are not ``0..n-1``; an unknown ``kind`` or operator name; a
            state node that is not the last node; a task node whose name is not in ``task_names``.
    """
    if not graphs:
        raise ValueError("pack_graphs needs at least one formula graph")
    task_ids = {name: i for i, name in enumerate(task_names)}
    if len(task_ids) != len(task_names):
        raise ValueError(f"duplicate task names in {list(task_names)}")
    n_max = max(g.number_of_nodes() for g in graphs)
    f_count = len(graphs)
    adj = torch.zeros(f_count, n_max, n_max)
    mask = torch.zeros(f_count, n_max, dtype=torch.bool)
    kind = torch.full((f_count, n_max), KIND_PAD, dtype=torch.long)
    task_index = torch.full((f_count, n_max), -1, dtype=torch.long)
    op_index = torch.full((f_count, n_max), -1, dtype=torch.long)
    for f, graph in enumerate(graphs):
        n = graph.number_of_nodes()
        if n == 0 or sorted(graph.nodes) != list(range(n)):
            raise ValueError(f"formula graph {f}: nodes must be the ints 0..n-1, got {sorted(graph.nodes)}")
        for v, data in graph.nodes(data=True):
            node_kind, name = data.get("kind"), data.get("name")
            if node_kind not in _KINDS:
                raise ValueError(f"formula graph {f}, node {v}: unknown kind {node_kind!r}")
            kind[f, v] = _KINDS[node_kind]
            if node_kind == "task":
                if name not in task_ids:
                    raise ValueError(f"formula graph {f}, node {v}: unknown task {name!r}; known: {list(task_names)}")
                task_index[f, v] = task_ids[name]
            elif node_kind == "op":
                if name not in OPERATORS:
                    raise ValueError(f"formula graph {f}, node {v}: unknown operator {name!r}; known: {list(OPERATORS)}")
                op_index[f, v] = OPERATORS.index(name)
            elif v != n - 1:
                raise ValueError(f"formula graph {f}: the state node must be the last node, found it at {v}")
        a = torch.eye(n)
        for u, v in graph.edges:
            if u != v:
                a[u, v] = a[v, u] = 1.0
        d_inv_sqrt = a.sum(dim=1).rsqrt()
        adj[f, :n, :n] = d_inv_sqrt[:, None] * a * d_inv_sqrt[None, :]
        mask[f, :n] = True
    return GraphBatch(adj=adj, mask=mask, kind=kind, task_index=task_index, op_index=op_index)
