"""Observation attacks (paper appendix D) in plain torch: untargeted, L-inf bounded, pixels kept in
[0, 1], the label the victim's own clean action, every random draw from the attack's own generator.

Every attack is called as ``attack(model, obs) -> obs_adv`` with ``model`` mapping ``(B, ...)``
observations to ``(B, |A|)`` logits. `make_attack` builds one by the name a .kpr file uses.
"""

from collections.abc import Callable

import torch
from torch import Tensor

from runtime.attacks.fgsm import FGSM, check_eps
from runtime.attacks.jitter import Jitter
from runtime.attacks.pgd import PGD
from runtime.attacks.square import Square

Attack = Callable[[Callable[[Tensor], Tensor], Tensor], Tensor]

ATTACKS: dict[str, Callable[[float, torch.Generator], Attack]] = {
    "fgsm": lambda eps, generator: FGSM(eps),
    "pgd": lambda eps, generator: PGD(eps, generator=generator),
    "jitter": lambda eps, generator: Jitter(eps, generator=generator),
    "square": lambda eps, generator: Square(eps, generator=generator),
}
"""The attacks by their .kpr names, with the paper's defaults (appendix D): PGD and Jitter 10 steps of
eps/4 from a random start, Square 100 queries per decision. FGSM draws no random numbers."""


def make_attack(name: str, eps: float, generator: torch.Generator) -> Attack:
    """The attack ``name`` at radius ``eps``; a ValueError names an unknown attack or a bad eps."""
    if name not in ATTACKS:
        raise ValueError(f"unknown attack {name!r}; known: {', '.join(ATTACKS)}")
    return ATTACKS[name](eps, generator)


__all__ = ["ATTACKS", "Attack", "FGSM", "PGD", "Jitter", "Square", "check_eps", "make_attack"]
