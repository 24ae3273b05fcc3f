"""Attack-agnostic adversarial training (paper section 4): the adversarial-training baseline.

The paper trains this baseline "over a union of commonly-known attacks, including the attacks that we
evaluate on", to approximate an attack-agnostic defence. Here that is DQN (`runtime.learn.dqn`) with
Goodfellow et al.'s (2015) adversarial objective on every minibatch of states::

    attack ~ Uniform(attacks)                      one draw per minibatch, from the adversary's generator
    s_adv  = attack(Q, s)                          untargeted, label = argmax_a Q(s, a), |s_adv - s|_inf <= eps
    loss   = w * TD(Q(s, a), y) + (1 - w) * TD(Q(s_adv, a), y)
    y      = r + gamma * (1 - terminated) * max_a' Q_target(s', a')     (from the clean s', as usual)

so the network learns the same Q-values for a state and for its perturbations. The attack is computed on
the online network as it is at that step (its parameters get no gradient from the attack itself); acting
in the environment stays on clean observations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from runtime.attacks import ATTACKS, AttackSettings, make_attack


@dataclass(frozen=True)
class AdversarialConfig:
    """Every adversarial-training hyper-parameter (the DQN ones stay in `DQNConfig`)."""

    eps: float
    """L-inf radius of the training perturbations (the study's eps)."""
    attacks: tuple[str, ...] = tuple(ATTACKS)
    """The union sampled from, one attack per minibatch."""
    settings: AttackSettings = AttackSettings()
    """The attacks' own settings (the paper's defaults)."""
    clean_weight: float = 0.5
    """``w`` of the objective: Goodfellow et al.'s alpha = 0.5 weighs clean and adversarial states equally."""
    seed: int = 0


class UnionAdversary:
    """Perturbs a minibatch with an attack drawn uniformly from ``config.attacks``.

    One `torch.Generator` (seeded by ``config.seed``, on ``device``) draws both the attack and the attacks'
    own random numbers, so a training run is a pure function of its seeds.
    """

    def __init__(self, config: AdversarialConfig, device: str | torch.device = "cpu") -> None:
        if not config.attacks:
            raise ValueError("adversarial training needs at least one attack")
        if not 0.0 <= config.clean_weight <= 1.0:
            raise ValueError(f"clean_weight must be in [0, 1], got {config.clean_weight!r}")
        self.config = config
        self.generator = torch.Generator(device=device).manual_seed(config.seed)
        self.attacks = [make_attack(name, config.eps, self.generator, config.settings) for name in config.attacks]
        self.counts = dict.fromkeys(config.attacks, 0)
        """How many minibatches each attack perturbed."""

    @property
    def clean_weight(self) -> float:
        return self.config.clean_weight

    def get_state(self) -> dict:
        """The generator's state and the counts, for a learner's resume file."""
        return {"generator": self.generator.get_state(), "counts": dict(self.counts)}

    def set_state(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
        self.counts.update(state["counts"])

    def __call__(self, model: nn.Module, obs: Tensor) -> Tensor:
        """``obs`` ``(B, ...)`` in [0, 1] -> perturbed ``(B, ...)``, detached, within the eps ball."""
        i = int(torch.randint(len(self.attacks), (1,), generator=self.generator, device=self.generator.device))
        self.counts[self.config.attacks[i]] += 1
        return self.attacks[i](model, obs)
