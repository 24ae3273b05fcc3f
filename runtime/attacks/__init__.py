"""Observation attacks (paper appendix D) in plain torch: untargeted, L-inf bounded, pixels kept in
[0, 1], the label the victim's own clean action, every random draw from the attack's own generator, on
that generator's device (a CUDA generator draws on the GPU; the observations may live anywhere).

Every attack is called as ``attack(model, obs) -> obs_adv`` with ``model`` mapping ``(B, ...)``
observations to ``(B, |A|)`` logits. `make_attack` builds one by the name a .kpr file uses: the per-step
attacks of `ATTACKS`, and `LEARNED`, whose director is trained per victim first
(`runtime.learn.attacker`).
"""

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from runtime.attacks.fgsm import FGSM, check_eps
from runtime.attacks.jitter import Jitter
from runtime.attacks.learned import DirectedPGD, LearnedAttack
from runtime.attacks.pgd import PGD
from runtime.attacks.square import Square

Attack = Callable[[Callable[[Tensor], Tensor], Tensor], Tensor]


PROTOCOL_VERSION = 1
"""`AttackSettings.record`'s layout (results.json ``attack_protocol``): raised when a field changes meaning."""

LOSSES = {
    "fgsm": "cross-entropy of the victim's logits against its clean greedy action, one signed-gradient step "
            "of eps (eq. 9)",
    "pgd": "the same cross-entropy, ascended by signed-gradient steps projected onto the eps ball (eq. 10)",
    "jitter": "Jitter's loss: the squared distance of a scaled, noised softmax from the clean action's one-hot, "
              "divided by the perturbation's norm once the action changed (eq. 11)",
    "square": "the margin of the clean action's logit over the best other (eq. 12), lowered by random "
              "squares of +-eps, no gradient",
    "learned": "the victim's return, lowered by a director trained with PPO on the negated main-task reward "
               "(the victim frozen) that picks per state a target action or the push off the victim's own; a "
               "PGD descends the cross-entropy to the target, or ascends it against the victim's action, within "
               "the eps ball",
}
"""What each attack maximises (or, for Square, minimises), against the victim's clean action."""


@dataclass(frozen=True)
class AttackSettings:
    """The attacks' own settings, the paper's defaults (appendix D): PGD and Jitter 10 steps of eps/4
    from a random start, Square 100 queries per decision. Part of every evaluation cell's key (the
    defaults of `pgd_restarts` and `pgd_step` are left out of it, so the paper's keys stay as they were)."""

    pgd_steps: int = 10
    jitter_steps: int = 10
    square_queries: int = 100
    pgd_restarts: int = 1
    """PGD's random starts a decision: the first start's result that changes the victim's action, else
    the one of highest loss; the first start is the one-start attack's."""
    pgd_step: float = 0.25
    """PGD's step size as a fraction of eps (2.5 / steps, Madry et al.'s rule: the paper's 1/4 at 10)."""

    def forwards(self, attack: str) -> int:
        """Model passes (forward or forward-and-backward) an attack spends per decision: 0 for ``"none"``
        (no attack), 1 for FGSM, the steps of PGD and Jitter, the queries of Square. The evaluation runs
        cheap cells first by it, so an interrupted study has its cheap columns whole."""
        return {"none": 0, "fgsm": 1, "pgd": self.pgd_steps * self.pgd_restarts, "jitter": self.jitter_steps,
                "square": self.square_queries, LEARNED: self.pgd_steps + 1}[attack]

    def of(self, attack: str) -> dict[str, float]:
        """The settings of one attack (and its cells' key): its constructor's keyword arguments, PGD's
        step as a fraction of eps; the learned attack's are its directed PGD's."""
        pgd: dict[str, float] = {"steps": self.pgd_steps}
        pgd |= {"restarts": self.pgd_restarts} if self.pgd_restarts != 1 else {}
        pgd |= {"step": self.pgd_step} if self.pgd_step != 0.25 else {}
        return {"fgsm": {}, "pgd": pgd, "jitter": {"steps": self.jitter_steps},
                "square": {"n_queries": self.square_queries},
                LEARNED: {"steps": self.pgd_steps} | ({"step": self.pgd_step} if self.pgd_step != 0.25 else {})}[attack]

    def record(self, protocol: str, attacks: Sequence[str], director: dict | None = None) -> dict:
        """The protocol as results.json keeps it and the report prints it: its name and version, and per
        attack run its settings, whether it starts at random, and the loss it maximises; the learned
        attack's also how its ``director`` is trained (`runtime.learn.attacker.director_record`)."""
        out = {"name": protocol, "version": PROTOCOL_VERSION, "attacks": {
            a: {**self.of(a), "step_size_of_eps": self.pgd_step if a in ("pgd", LEARNED) else 0.25 if a == "jitter" else None,
                "random_start": a in ("pgd", "jitter", LEARNED), "loss": LOSSES[a]} for a in attacks}}
        if LEARNED in out["attacks"] and director is not None:
            out["attacks"][LEARNED]["director"] = director
        return out


LEARNED = "learned"
"""The learned adversary's name (`runtime.attacks.learned`): not in `ATTACKS`, as it needs a director
trained against its victim (`make_attack`'s ``director``)."""

ATTACKS: dict[str, Callable[[float, torch.Generator, AttackSettings], Attack]] = {
    "fgsm": lambda eps, generator, s: FGSM(eps),
    "pgd": lambda eps, generator, s: PGD(eps, alpha=eps * s.pgd_step, steps=s.pgd_steps, restarts=s.pgd_restarts,
                                         generator=generator),
    "jitter": lambda eps, generator, s: Jitter(eps, generator=generator, **s.of("jitter")),
    "square": lambda eps, generator, s: Square(eps, generator=generator, **s.of("square")),
}
"""The per-step attacks by their `kprlang.registry.ATTACKS` names. FGSM draws no random numbers."""


PROTOCOLS: dict[str, AttackSettings] = {
    "paper": AttackSettings(),
    "pgd50": AttackSettings(pgd_steps=50, pgd_step=0.05),
    "pgd50_restarts": AttackSettings(pgd_steps=50, pgd_step=0.05, pgd_restarts=5),
}
"""The evaluation's attack settings by `kprlang.registry.ATTACK_PROTOCOLS` name (`experiment { protocol }`)."""


def directed_pgd(eps: float, generator: torch.Generator, settings: AttackSettings = AttackSettings()) -> DirectedPGD:
    """The learned attack's actor at radius ``eps``: the settings' PGD steps of ``pgd_step * eps``, one
    random start (``pgd_restarts`` does not apply: the direction, not the luck of a start, is what the
    director chooses), drawn from ``generator``."""
    return DirectedPGD(eps, alpha=eps * settings.pgd_step, steps=settings.pgd_steps, generator=generator)


def make_attack(name: str, eps: float, generator: torch.Generator, settings: AttackSettings = AttackSettings(),
                director: torch.nn.Module | None = None) -> Attack:
    """The attack ``name`` at radius ``eps``: for `LEARNED`, ``director`` (its trained director) with a
    directed PGD of the settings' PGD steps and step size. A ValueError names an unknown attack, a bad
    eps, or a learned attack without its director."""
    if name == LEARNED:
        if director is None:
            raise ValueError("the learned attack needs its director, trained against the victim "
                             "(runtime.learn.attacker.train_attacker)")
        return LearnedAttack(director, directed_pgd(eps, generator, settings))
    if name not in ATTACKS:
        raise ValueError(f"unknown attack {name!r}; known: {', '.join([*ATTACKS, LEARNED])}")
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


__all__ = ["JOINABLE", "joined", "ATTACKS", "LEARNED", "LearnedAttack", "DirectedPGD", "directed_pgd", "LOSSES", "PROTOCOLS", "PROTOCOL_VERSION", "Attack", "AttackSettings", "FGSM", "PGD", "Jitter", "Square", "check_eps", "make_attack"]
