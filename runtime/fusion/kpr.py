"""The KPR fusion network: one GNN policy per formula graph (paper section 3.2, eq. 3-7, appendix E)."""

from __future__ import annotations

from collections.abc import Sequence

import networkx as nx
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from runtime.fusion.gcn import NormalisedGCNConv
from runtime.fusion.gmt import GraphMultisetPooling
from runtime.fusion.graphs import KIND_OP, KIND_STATE, KIND_TASK, OPERATORS, GraphBatch, drop_state_node, pack_graphs


class KPRNet(nn.Module):
    """:math:`p_{k_i}(a \\mid s) = f(\\mathcal{G}_{k_i})` for every formula graph at once (eq. 3).

    Node features (width ``C0 = |A| + len(task_names)``), per state:

    * an auxiliary task leaf ``T``: ``[pi_T(a|s) ; one_hot(T)]``, its policy's action distribution and
      its task identifier;
    * the main task leaf ``task_names[0]``: a learned embedding of width ``C0``, initialised to
      ``[uniform ; one_hot(main)]``. It reads no input: the training target (eq. 7) is the main
      policy's argmax, and feeding its distribution in would let the GNN copy it (DESIGN.md section 3).
      Beyond the paper, ``main_leaf=True`` makes it a leaf like the others, ``[p_TM(a|s) ; one_hot(main)]``
      with ``p_TM`` the first of the input distributions (``kpr_members`` gives it the ensemble's mean
      distribution), replaced by the learned embedding on a random ``leaf_dropout`` fraction of the
      states while training, so that the network also learns to decide without it;
    * an operator node: a fixed random vector per operator (uniform in ``[0, 1)``, drawn from ``seed``,
      a buffer, so it is saved in the state dict);
    * the state node: a learned linear projection of the VAE latent ``z_s``. With
      ``use_state_node=False`` the state node is removed from every graph before packing (so the
      normalisation of eq. 4 is that of the smaller graph) and ``z`` is ignored.

    Then three `NormalisedGCNConv` layers (eq. 4, widths ``hidden``) with ReLU, `GraphMultisetPooling`
    (eq. 3, 5, 6) to one vector per graph, and ``Linear(d, 64) -> ReLU -> Linear(64, |A|)`` to logits.
    All formulas are padded to one size and batched with the states: one batched matmul per layer.

    Args:
        n_actions: ``|A|``.
        task_names: ``[main, aux_1, ..., aux_n]``; the aux distributions come in this order.
        graphs: the formula graphs (`kprlang.ir` format), every task node named in ``task_names``.
        latent_dim: width of ``z_s``; may be None when ``use_state_node`` is False.
        use_state_node: keep the state node (and its projection of ``z_s``).
        hidden: the three GCN widths (appendix E: 64, 32, 64); the pooling works at ``hidden[-1]``.
        seeds_k: seeds of the first pooling (:math:`h_k`); 3 is GMT's pooling ratio 0.25 of a formula
            of about 12 nodes.
        heads: attention heads (GMT's default 4); must divide ``hidden[-1]``.
        main_leaf: the main task's node carries the first input distribution (beyond the paper).
        leaf_dropout: with ``main_leaf``, the probability that a training state's main leaf is the
            learned embedding instead (drawn per state from its own generator, seeded by ``seed``).
        seed: seeds the operator vectors, the parameter initialisation and the leaf dropout (the global
            RNG is untouched).

    Shapes:
        aux_probs: ``(B, n_aux, |A|)``, ``n_aux = len(task_names) - 1``; with ``main_leaf``
            ``(B, n_aux + 1, |A|)``, the main task's distribution first, then ``task_names[1:]``'s;
        z: ``(B, latent_dim)``, or None without a state node;
        output: ``(B, F, |A|)`` logits, one policy per formula, differentiable w.r.t. both inputs.
    """

    def __init__(
        self,
        n_actions: int,
        task_names: Sequence[str],
        graphs: Sequence[nx.Graph],
        latent_dim: int | None,
        use_state_node: bool = True,
        hidden: Sequence[int] = (64, 32, 64),
        seeds_k: int = 3,
        heads: int = 4,
        main_leaf: bool = False,
        leaf_dropout: float = 0.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if len(hidden) != 3:
            raise ValueError(f"hidden must give the three GCN widths, got {tuple(hidden)}")
        if len(task_names) < 2:
            raise ValueError(f"task_names needs the main task and at least one auxiliary task, got {list(task_names)}")
        if use_state_node and latent_dim is None:
            raise ValueError("latent_dim is required when use_state_node is True")
        if not 0.0 <= leaf_dropout < 1.0 or (leaf_dropout and not main_leaf):
            raise ValueError(f"leaf_dropout must be in [0, 1) and needs main_leaf=True, got {leaf_dropout}")
        self.n_actions = n_actions
        self.task_names = tuple(task_names)
        self.n_aux = len(task_names) - 1
        self.main_leaf = main_leaf
        self.leaf_dropout = leaf_dropout
        self.n_inputs = self.n_aux + int(main_leaf)
        self.latent_dim = latent_dim
        self.use_state_node = use_state_node
        in_channels = n_actions + len(task_names)

        batch = pack_graphs(graphs if use_state_node else [drop_state_node(g) for g in graphs], task_names)
        has_state = (batch.kind == KIND_STATE).any(dim=1)
        if use_state_node and not bool(has_state.all()):
            missing = [i for i, ok in enumerate(has_state.tolist()) if not ok]
            raise ValueError(f"use_state_node=True but formula graphs {missing} have no state node")
        self.num_formulas = batch.num_graphs
        # Derived from the constructor's arguments, so moved by .to() but not saved.
        self.register_buffer("adj", batch.adj, persistent=False)
        self.register_buffer("mask", batch.mask, persistent=False)
        self.register_buffer("node_source", self._node_sources(batch).flatten(), persistent=False)
        self.register_buffer("aux_one_hot", torch.eye(len(task_names))[int(not main_leaf):], persistent=False)
        self._dropout_seed = seed
        self._dropout_generator: torch.Generator | None = None

        generator = torch.Generator().manual_seed(seed)
        self.register_buffer("op_features", torch.rand(len(OPERATORS), in_channels, generator=generator))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.main_embedding = nn.Parameter(torch.empty(1, in_channels))
            self.state_proj = nn.Linear(latent_dim, in_channels) if use_state_node else None
            widths = (in_channels, *hidden)
            self.convs = nn.ModuleList(NormalisedGCNConv(widths[i], widths[i + 1]) for i in range(3))
            self.pool = GraphMultisetPooling(hidden[-1], seeds_k, heads)
            self.head = nn.Sequential(nn.Linear(hidden[-1], 64), nn.ReLU(), nn.Linear(64, n_actions))
            self.reset_parameters()

    def _node_sources(self, batch: GraphBatch) -> Tensor:
        """``(F, N)``: for each node slot, its row in the per-state feature table of `node_features`:
        ``[aux_1 .. aux_n, main, op_1 .. op_5, state (with a state node), zero (padding)]``; with a main
        leaf ``[main leaf, aux_1 .. aux_n, main embedding, ...]``."""
        op_row = self.n_inputs + 1
        state_row = op_row + len(OPERATORS)
        source = torch.full_like(batch.kind, state_row + int(self.use_state_node))
        is_task = batch.kind == KIND_TASK
        task = batch.task_index[is_task]
        source[is_task] = task if self.main_leaf else torch.where(task == 0, self.n_aux, task - 1)
        is_op = batch.kind == KIND_OP
        source[is_op] = op_row + batch.op_index[is_op]
        source[batch.kind == KIND_STATE] = state_row
        return source

    def reset_parameters(self) -> None:
        """Re-initialise the learned parameters from the global RNG (the constructor does it from
        ``seed``); the operator vectors are fixed and stay."""
        with torch.no_grad():
            self.main_embedding.zero_()
            self.main_embedding[0, : self.n_actions] = 1.0 / self.n_actions
            self.main_embedding[0, self.n_actions] = 1.0
        if self.state_proj is not None:
            self.state_proj.reset_parameters()
        for conv in self.convs:
            conv.reset_parameters()
        self.pool.reset_parameters()
        for layer in self.head:
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()

    def node_features(self, aux_probs: Tensor, z: Tensor | None) -> Tensor:
        """The input node features ``(B, F, N, C0)`` (see the class docstring; padding slots are zero)."""
        b = aux_probs.shape[0]
        leaves = torch.cat([aux_probs, self.aux_one_hot.expand(b, -1, -1)], dim=-1)
        embedding = self.main_embedding.expand(b, -1, -1)
        if self.main_leaf and self.training and self.leaf_dropout > 0:
            dropped = torch.rand(b, 1, 1, generator=self._generator(aux_probs.device), device=aux_probs.device)
            leaves = torch.cat([torch.where(dropped < self.leaf_dropout, embedding, leaves[:, :1]), leaves[:, 1:]], 1)
        rows = [leaves, embedding, self.op_features.expand(b, -1, -1)]
        if self.state_proj is not None:
            if z is None:
                raise ValueError("this KPRNet has a state node: pass the VAE latent z (B, latent_dim)")
            rows.append(self.state_proj(z).unsqueeze(1))
        rows.append(aux_probs.new_zeros(b, 1, rows[0].shape[-1]))
        table = torch.cat(rows, dim=1)  # (B, n_inputs + 7 (+ 1 with a state node), C0)
        return table.index_select(1, self.node_source).unflatten(1, self.mask.shape)

    def _generator(self, device: torch.device) -> torch.Generator:
        """The leaf dropout's generator, on the inputs' device, seeded once from ``seed``."""
        if self._dropout_generator is None or self._dropout_generator.device != device:
            self._dropout_generator = torch.Generator(device=device).manual_seed(self._dropout_seed)
        return self._dropout_generator

    def forward(self, aux_probs: Tensor, z: Tensor | None = None) -> Tensor:
        if aux_probs.dim() != 3 or aux_probs.shape[1:] != (self.n_inputs, self.n_actions):
            raise ValueError(f"aux_probs must be (B, {self.n_inputs}, {self.n_actions}), got {tuple(aux_probs.shape)}")
        if self.state_proj is not None and z is not None and z.shape != (aux_probs.shape[0], self.latent_dim):
            raise ValueError(f"z must be ({aux_probs.shape[0]}, {self.latent_dim}), got {tuple(z.shape)}")
        x = self.node_features(aux_probs, z)
        for conv in self.convs:
            x = conv(x, self.adj, self.mask).relu_()  # in place on the conv's fresh output
        return self.head(self.pool(x, self.adj, self.mask))


def fusion_loss(logits: Tensor, target_actions: Tensor) -> Tensor:
    """Eq. 7 on a batch: the cross-entropy of every formula policy against the main policy's argmax
    action, summed over the ``F`` formulas and averaged over the ``B`` states (the expectation over
    trajectories of eq. 7 becomes the batch mean; the sum over time steps is absorbed in it).

    Shapes: logits ``(B, F, A)``, target_actions ``(B,)`` long; returns a scalar.
    """
    if logits.dim() != 3 or target_actions.shape != logits.shape[:1]:
        raise ValueError(f"fusion_loss expects logits (B, F, A) and targets (B,), got {tuple(logits.shape)} and {tuple(target_actions.shape)}")
    targets = target_actions.unsqueeze(1).expand(-1, logits.shape[1])
    return F.cross_entropy(logits.transpose(1, 2), targets, reduction="none").sum(dim=1).mean()
