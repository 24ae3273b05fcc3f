"""Observation attacks (paper appendix D) in plain torch: untargeted, L-inf bounded, pixels kept in
[0, 1], the label the victim's own clean action, every random draw from the attack's own generator, on
that generator's device (a CUDA generator draws on the GPU; the observations may live anywhere).

Every attack is called as ``attack(model, obs) -> obs_adv`` with ``model`` mapping ``(B, ...)``
observations to ``(B, |A|)`` logits. `make_attack` builds one by the name a .kpr file uses.
"""

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from runtime.attacks.fgsm import FGSM, check_eps
from runtime.attacks.jitter import Jitter
from runtime.attacks.pgd import PGD
from runtime.attacks.square import Square

Attack = Callable[[Callable[[Tensor], Tensor], Tensor], Tensor]


@dataclass(frozen=True)
class AttackSettings:
    """The attacks' own settings, the paper's defaults (appendix D): PGD and Jitter 10 steps of eps/4
    from a random start, Square 100 queries per decision. Part of every evaluation cell's key."""

    pgd_steps: int = 10
    jitter_steps: int = 10
    square_queries: int = 100

    def forwards(self, attack: str) -> int:
        """Model passes (forward or forward-and-backward) an attack spends per decision: 0 for ``"none"``
        (no attack), 1 for FGSM, the steps of PGD and Jitter, the queries of Square. The evaluation runs
        cheap cells first by it, so an interrupted study has its cheap columns whole."""
        return 0 if attack == "none" else max([1, *self.of(attack).values()])

    def of(self, attack: str) -> dict[str, int]:
        """The settings of one attack, as its constructor's keyword arguments (and its cells' key)."""
        return {"fgsm": {}, "pgd": {"steps": self.pgd_steps}, "jitter": {"steps": self.jitter_steps},
                "square": {"n_queries": self.square_queries}}[attack]


ATTACKS: dict[str, Callable[[float, torch.Generator, AttackSettings], Attack]] = {
    "fgsm": lambda eps, generator, s: FGSM(eps),
    "pgd": lambda eps, generator, s: PGD(eps, generator=generator, **s.of("pgd")),
    "jitter": lambda eps, generator, s: Jitter(eps, generator=generator, **s.of("jitter")),
    "square": lambda eps, generator, s: Square(eps, generator=generator, **s.of("square")),
}
"""The attacks by their `kprlang.registry.ATTACKS` names. FGSM draws no random numbers."""


def make_attack(name: str, eps: float, generator: torch.Generator, settings: AttackSettings = AttackSettings()) -> Attack:
    """The attack ``name`` at radius ``eps``; a ValueError names an unknown attack or a bad eps."""
    if name not in ATTACKS:
        raise ValueError(f"unknown attack {name!r}; known: {', '.join(ATTACKS)}")
    return ATTACKS[name](eps, generator, settings)


JOINABLE: frozenset[str] = frozenset({"fgsm", "pgd", "jitter"})
"""The attacks whose call over several cells' observations joined in one batch is, row for row, each
cell's own call (`joined`): per-sample losses, and FGSM draws nothing, PGD and Jitter draw per row.
Square is not: one square position per query serves the whole batch, and it stops when the whole
batch is fooled."""


def joined(attacks: Sequence[Attack], rows: Sequence[int]) -> Attack:
    """One call standing for the calls of several cells' attacks (the same attack, eps and settings,
    each with its own generator) on their observations concatenated, ``rows[k]`` of them from cell ``k``
    (0: a cell with no episode left, which draws nothing): cell ``k``'s rows of the result are what
    ``attacks[k]`` returns on its rows alone, given a victim whose outputs do not depend on the batch
    (a network in eval mode). Only for the `JOINABLE` attacks."""
    first = attacks[0]
    if isinstance(first, FGSM):
        return first
    if not isinstance(first, PGD):
        raise TypeError(f"{first!r} cannot be called on a joined batch")
    call = copy.copy(first)
    call.parts = tuple((a.generator, n) for a, n in zip(attacks, rows) if n > 0)  # type: ignore[attr-defined]
    return call


__all__ = ["JOINABLE", "joined", "ATTACKS", "Attack", "AttackSettings", "FGSM", "PGD", "Jitter", "Square", "check_eps", "make_attack"]
