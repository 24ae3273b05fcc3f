"""A learned adversary: a director trained by RL chooses, from the state, where the victim's decision is
to be pushed, and a PGD realises it within the eps ball (the design of PA-AD, Sun et al. 2022, with the
director's policy-space directions restricted to the vertices of the action simplex, and the per-step
attack's own direction beside them).

SA-MDP (Zhang et al. 2020, 2021) shows the strongest observation attack on a fixed policy is itself an
optimal policy, of the MDP whose actions are the perturbations and whose reward is the victim's
negated: `runtime.learn.attacker` trains one. Learning the perturbation itself (a Gaussian policy over
every observation entry) is hard beyond small vector observations; a director over ``|A| + 1``
directions learns *which* decision costs the victim most and leaves *how* to the gradient. Direction
``a < |A|`` pulls the victim towards action ``a`` (its own action: no push); direction ``|A|`` pushes it
off its own action to whichever is nearest, what PGD does at every step. So the director can do what
PGD does, and pick its moments and targets where that hurts the episode more.

The director reads the clean observation, as an attacker that sees the true state:
``d = argmax director(s)``, then ``s' = DirectedPGD(victim, s, d)``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from runtime.attacks.pgd import PGD


class DirectedPGD(PGD):
    """PGD along a direction per sample: towards a target action, or away from the victim's own.

    ``directions`` ``(B,)`` in ``[0, |A|]``: ``d < |A|`` descends the cross-entropy against action ``d``,
    ``d = |A|`` ascends it against the victim's clean greedy action (`PGD` itself), so the ascended loss is

    .. math::
        J_i(x) = \\begin{cases} -\\mathrm{CE}(f(x), d_i) & d_i < |A| \\\\
                                  \\mathrm{CE}(f(x), \\arg\\max f(x_i)) & d_i = |A| \\end{cases},
        \\quad x'_{t+1} = \\mathrm{Proj}\\big(x'_t + \\alpha\\, \\mathrm{sign}(\\nabla_x J(x'_t))\\big),

    from a random start in the ball, ``steps`` steps of ``alpha``, one start."""

    name = "directed PGD"

    def __init__(self, eps: float, alpha: float | None = None, steps: int = 10,
                 generator: torch.Generator | None = None) -> None:
        super().__init__(eps, alpha=alpha, steps=steps, generator=generator)
        self._away: Tensor | None = None

    def loss(self, logits: Tensor, labels: Tensor, x: Tensor, x0: Tensor) -> Tensor:
        ce = F.cross_entropy(logits, labels, reduction="none")
        return torch.where(self._away, ce, -ce)

    def __call__(self, model: Callable[[Tensor], Tensor], obs: Tensor, directions: Tensor | None = None) -> Tensor:
        """``obs`` ``(B, ...)`` -> perturbed ``(B, ...)`` along ``directions`` ``(B,)`` (required)."""
        if directions is None:
            raise ValueError("directed PGD needs a direction per sample")
        x0 = obs.detach()
        with torch.no_grad():
            logits = model(x0)
        n_actions = logits.shape[1]
        self._away = directions == n_actions
        labels = torch.where(self._away, logits.argmax(dim=1), directions.clamp(max=n_actions - 1))
        try:
            return super().__call__(model, x0, labels)
        finally:
            self._away = None


class LearnedAttack:
    """``attack(model, obs)``: the trained ``director``'s greedy direction for each observation, realised
    on ``model`` by ``actor``.

    Args:
        director: ``(B, *obs_shape)`` observations in [0, 1] -> ``(B, |A| + 1)`` logits over directions
            (`runtime.learn.attacker.train_attacker`'s actor), frozen.
        actor: the directed PGD that moves the victim's decision.
    """

    name = "learned"

    def __init__(self, director: nn.Module, actor: DirectedPGD) -> None:
        self.director = director
        self.actor = actor
        self.eps = actor.eps

    def directions(self, obs: Tensor) -> Tensor:
        """``(B,)`` where the director pushes the victim's decision in each state."""
        with torch.no_grad():
            return self.director(obs).argmax(dim=1)

    def __call__(self, model: Callable[[Tensor], Tensor], obs: Tensor) -> Tensor:
        return self.actor(model, obs.detach(), self.directions(obs.detach()))

    def __repr__(self) -> str:
        return f"LearnedAttack(eps={self.eps}, actor={self.actor!r})"
