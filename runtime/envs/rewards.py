"""A task's reward compiled once into a function of what the environment reported on a step.

The checker has validated every event and argument of a `kprlang.ir.Reward` against the env's
vocabulary; an adapter supplies how each event's value is read from its per-step report (for Atari, a
`runtime.envs.atari.StepEvents`). The compiled reward of ``r = sum_i coef_i * event_i + c`` is then::

    r_t = sum_i coef_i * value_i(report_t, **args_i) + c        (n,) float32 over the batch
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from kprlang.ir import Reward

EventValue = Callable[..., np.ndarray]
"""``value(report, **args) -> (n,)`` float: an event's value per env on one step (1/0 for a flag,
counts or magnitudes otherwise)."""


@dataclass(frozen=True)
class CompiledReward:
    terms: tuple[tuple[float, EventValue, dict[str, Any]], ...]
    constant: float
    events: frozenset[str]
    """The event names the reward reads (an adapter skips reporting what no term reads)."""

    def __call__(self, report: Any) -> np.ndarray:
        total: np.ndarray | float = self.constant
        for coef, value, args in self.terms:
            total = total + coef * value(report, **args)
        return np.asarray(total, np.float32)


def compile_reward(reward: Reward, values: Mapping[str, EventValue]) -> CompiledReward:
    """``reward`` over the event readers ``values`` (by event name); an event the adapter cannot read is
    a ValueError naming it (the checker's vocabulary and the adapter disagree)."""
    terms = []
    for term in reward.event_terms:
        assert term.event is not None
        if term.event.name not in values:
            raise ValueError(f"this environment reports no event {term.event.name!r} (it reports "
                             f"{', '.join(sorted(values))})")
        terms.append((term.coef, values[term.event.name], dict(term.event.args)))
    return CompiledReward(terms=tuple(terms), constant=reward.constant,
                          events=frozenset(t.event.name for t in reward.event_terms if t.event is not None))
