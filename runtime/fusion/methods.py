"""The compared decision makers (paper section 4): each maps an observation batch to actions.

Every method has ``act(obs) -> (B,) actions`` (what is evaluated) and ``logits(obs) -> (B, |A|)``, its
differentiable path (what an adaptive, ``target = self`` attack differentiates):

* `PolicyMethod` (the main policy, the distilled student, the adversarially trained policy): its logits;
* `EnsembleMethod` (5 main policies of different seeds): majority vote of their argmax actions; ties
  go to the higher mean probability, then the lower action index. Its logits: the members' mean logits;
* `MLPFusionMethod`: the auxiliary policies' distributions through `MLPFusion`;
* `KPRMethod`: its leaves' distributions (and the frozen VAE latent) through `KPRNet`, then
  the vote of eq. 8 (`runtime.fusion.vote.vote`). Its logits replace the non-differentiable vote by the
  mean log-probability of the formulas the vote keeps. Its leaves are the auxiliary policies, and for a
  network with a main leaf (``kpr_members``) first the ensemble as one policy (`MeanPolicy`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from runtime.fusion.vote import entropy, vote


def aux_distributions(aux: Sequence[nn.Module], obs: Tensor) -> Tensor:
    """``(B, n_aux, |A|)``: softmax of each auxiliary policy's logits (Q-values for DQN policies)."""
    return torch.stack([F.softmax(p(obs), dim=-1) for p in aux], dim=1)


@dataclass
class PolicyMethod:
    name: str
    net: nn.Module

    def logits(self, obs: Tensor) -> Tensor:
        return self.net(obs)

    @torch.no_grad()
    def act(self, obs: Tensor) -> Tensor:
        return self.net(obs).argmax(dim=1)


@dataclass
class EnsembleMethod:
    name: str
    members: Sequence[nn.Module]

    def logits(self, obs: Tensor) -> Tensor:
        return torch.stack([m(obs) for m in self.members]).mean(dim=0)

    @torch.no_grad()
    def act(self, obs: Tensor) -> Tensor:
        logits = torch.stack([m(obs) for m in self.members])  # (M, B, A)
        votes = F.one_hot(logits.argmax(dim=-1), logits.shape[-1]).sum(dim=0).float()  # (B, A)
        mean_prob = F.softmax(logits, dim=-1).mean(dim=0)
        best = votes == votes.max(dim=1, keepdim=True).values
        return mean_prob.masked_fill(~best, -1.0).argmax(dim=1)


class MeanPolicy(nn.Module):
    """Several policies as one leaf: ``log(mean_m softmax(logits_m(obs)))``, whose softmax is the members'
    mean action distribution ``(B, |A|)`` (differentiable through every member)."""

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, obs: Tensor) -> Tensor:
        return torch.stack([F.softmax(m(obs), dim=-1) for m in self.members]).mean(dim=0).clamp_min(1e-12).log()


@dataclass
class MLPFusionMethod:
    name: str
    aux: Sequence[nn.Module]
    fusion: nn.Module

    def logits(self, obs: Tensor) -> Tensor:
        return self.fusion(aux_distributions(self.aux, obs))

    @torch.no_grad()
    def act(self, obs: Tensor) -> Tensor:
        return self.logits(obs).argmax(dim=1)


@dataclass
class KPRMethod:
    name: str
    aux: Sequence[nn.Module]
    """The leaves' policies in the order of the KPRNet's inputs: ``task_names[1:]``, after the main
    leaf's (a `MeanPolicy` of the ensemble) where the network has one."""
    fusion: nn.Module
    encoder: nn.Module | None
    """The frozen VAE (its ``embed``), or None for the no-state-node ablation."""
    k: int = 3

    def formula_probs(self, obs: Tensor) -> Tensor:
        """``(B, F, |A|)``: one action distribution per formula."""
        z = self.encoder.embed(obs) if self.encoder is not None else None
        return F.softmax(self.fusion(aux_distributions(self.aux, obs), z), dim=-1)

    def logits(self, obs: Tensor) -> Tensor:
        probs = self.formula_probs(obs)
        keep = min(self.k, probs.shape[1])
        order = entropy(probs).sort(dim=1, stable=True).indices[:, :keep]
        kept = probs.gather(1, order.unsqueeze(-1).expand(-1, -1, probs.shape[-1]))
        return kept.clamp_min(1e-12).log().mean(dim=1)

    @torch.no_grad()
    def act(self, obs: Tensor) -> Tensor:
        return vote(self.formula_probs(obs), self.k)[1]
