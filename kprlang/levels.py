"""Knowledge levels drawn at random: ``rules low = sample(high, formulas = 2, tasks = 4, draws = 5)``.

A level of the paper's figure 4 is given by its size (how many formulas, how many auxiliary tasks they
mention); which formulas make it up is a choice that can decide the result. A sampled level is therefore
``draws`` distinct subsets of the base rule set, each of ``formulas`` formulas that mention ``tasks``
auxiliary tasks in all (any number when ``tasks`` is not given), drawn uniformly among all such subsets
and evaluated one by one; the report gives the level's mean and spread over its draws.

Draws depend on the seed alone, the same on every machine and Python version: they use only
`random.Random.random`, whose sequence for a given seed Python guarantees across versions.
"""

from __future__ import annotations

import itertools
import math
import random
from typing import Sequence

ENUMERATION_LIMIT = 100_000
"""Subsets enumerated at most (then drawn uniformly among those that meet the size); past it, subsets
are drawn at random and kept when they meet the size, `MAX_TRIES` per draw."""

MAX_TRIES = 1_000


class SampleError(ValueError):
    """The level cannot be drawn as asked; the message says why and what is possible."""


def _index(rng: random.Random, n: int) -> int:
    return min(int(rng.random() * n), n - 1)


def _choose(rng: random.Random, n: int, k: int) -> list[int]:
    """``k`` distinct indices of ``range(n)``, uniformly (a partial Fisher-Yates shuffle)."""
    pool = list(range(n))
    for i in range(k):
        j = i + _index(rng, n - i)
        pool[i], pool[j] = pool[j], pool[i]
    return pool[:k]


def draw_subsets(formula_tasks: Sequence[frozenset[str]], formulas: int, tasks: int | None, draws: int,
                 seed: int) -> list[tuple[int, ...]]:
    """``draws`` distinct subsets (sorted index tuples into ``formula_tasks``) of ``formulas`` formulas
    whose auxiliary tasks (``formula_tasks[i]`` for formula ``i``) number ``tasks`` in all.

    Raises `SampleError` when there are fewer such subsets than ``draws``.
    """
    n = len(formula_tasks)
    if formulas > n:
        raise SampleError(f"the base has {n} formula{'s' * (n != 1)}; cannot draw {formulas}")

    def fits(subset: Sequence[int]) -> bool:
        return tasks is None or len(frozenset().union(*(formula_tasks[i] for i in subset))) == tasks

    rng = random.Random(seed)
    if math.comb(n, formulas) <= ENUMERATION_LIMIT:
        candidates = [c for c in itertools.combinations(range(n), formulas) if fits(c)]
        if len(candidates) < draws:
            raise SampleError(_too_few(len(candidates), formula_tasks, formulas, tasks, draws))
        return sorted(candidates[i] for i in _choose(rng, len(candidates), draws))
    found: dict[tuple[int, ...], None] = {}
    tries = 0
    while len(found) < draws and tries < MAX_TRIES * draws:
        tries += 1
        c = tuple(sorted(_choose_sparse(rng, n, formulas)))
        if fits(c):
            found.setdefault(c)
    if len(found) < draws:
        raise SampleError(f"{tries:,} random subsets of {formulas} formulas gave {len(found)} distinct ones "
                          f"that mention {tasks} tasks, not {draws}")
    return sorted(found)


def _choose_sparse(rng: random.Random, n: int, k: int) -> set[int]:
    """``k`` distinct indices of a large ``range(n)`` without building it."""
    out: set[int] = set()
    while len(out) < k:
        out.add(_index(rng, n))
    return out


def _too_few(found: int, formula_tasks: Sequence[frozenset[str]], formulas: int, tasks: int | None,
             draws: int) -> str:
    what = f"{formulas} formula{'s' * (formulas != 1)}"
    if tasks is None:
        return f"there are {found} subsets of {what}, fewer than draws = {draws}"
    if found:
        return f"only {found} subset{'s' * (found != 1)} of {what} mention{'s' * (found == 1)} {tasks} tasks in all, fewer than draws = {draws}"
    sizes = sorted({len(frozenset().union(*(formula_tasks[i] for i in c)))
                    for c in itertools.islice(itertools.combinations(range(len(formula_tasks)), formulas),
                                              ENUMERATION_LIMIT)})
    return f"no subset of {what} mentions {tasks} tasks in all (they mention {_ranges(sizes)})"


def _ranges(sizes: list[int]) -> str:
    return ", ".join(map(str, sizes)) if len(sizes) <= 6 else f"{sizes[0]} to {sizes[-1]}"
