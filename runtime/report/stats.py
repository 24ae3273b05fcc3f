"""Across-seed statistics of a study, in the manner of rliable (Agarwal et al. 2021, "Deep RL at the
edge of the statistical precipice"): each seed is one run, a cell's score is the mean over its seeds
with a 95% percentile bootstrap interval over seeds, and a method's aggregate over the attacks is the
interquartile mean (IQM) with a stratified bootstrap interval (the attacks are the strata; each
bootstrap sample redraws the seeds of every attack independently).

A sampled knowledge level (`rules NAME = sample(...)`) has several draws per seed: a seed's score is the
mean over its draws (the level's expected score over draws), and the spread over draws is kept apart
(`Summary.draw_means`), since it measures the choice of formulas, not training noise.

The bootstrap generator is seeded (`BOOTSTRAP_SEED`): the same rows give the same intervals.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Iterable, Sequence

import numpy as np

from runtime.results import Aggregate, Row, Summary

BOOTSTRAP_REPS = 2000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95


def iqm(x: np.ndarray) -> float:
    """The interquartile mean of all entries of ``x``: the mean of what is left after dropping the
    lowest and the highest ``floor(n / 4)`` values (`scipy.stats.trim_mean(x, 0.25)`)."""
    v = np.sort(np.asarray(x, dtype=np.float64).ravel())
    k = int(0.25 * v.size)
    return float(v[k:v.size - k].mean())


def _interval(samples: np.ndarray) -> tuple[float, float]:
    lo, hi = np.percentile(samples, [100 * (1 - CONFIDENCE) / 2, 100 * (1 + CONFIDENCE) / 2])
    return float(lo), float(hi)


def bootstrap_mean_ci(scores: Sequence[float], reps: int = BOOTSTRAP_REPS,
                      seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean of ``scores`` (one per seed); one score: a point."""
    s = np.asarray(scores, dtype=np.float64)
    if s.size < 2:
        return float(s.mean()), float(s.mean())
    idx = np.random.default_rng(seed).integers(0, s.size, size=(reps, s.size))
    return _interval(s[idx].mean(axis=1))


def retention_interval(benign: Sequence[float], attacked: Sequence[float], reps: int = BOOTSTRAP_REPS,
                       seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """Retention ``mean(attacked) / mean(benign)`` of one cell over its episodes and its 95% percentile
    bootstrap interval, the two sets of episodes resampled independently (an attacked episode is not
    paired with a benign one: the attack changes where it goes). NaN where the benign mean is not positive
    (no return to keep)."""
    b, a = np.asarray(benign, dtype=np.float64), np.asarray(attacked, dtype=np.float64)
    if b.size == 0 or a.size == 0 or b.mean() <= 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    b_means = b[rng.integers(0, b.size, size=(reps, b.size))].mean(axis=1)
    a_means = a[rng.integers(0, a.size, size=(reps, a.size))].mean(axis=1)
    ratio = np.divide(a_means, b_means, out=np.full_like(a_means, np.nan), where=b_means > 0)
    lo, hi = np.nanpercentile(ratio, [100 * (1 - CONFIDENCE) / 2, 100 * (1 + CONFIDENCE) / 2])
    return float(a.mean() / b.mean()), float(lo), float(hi)


def stratified_bootstrap_iqm(scores: np.ndarray, reps: int = BOOTSTRAP_REPS,
                             seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """IQM of ``scores`` ``(n_seeds, n_strata)`` and its stratified bootstrap 95% interval: each sample
    redraws ``n_seeds`` seeds with replacement in every stratum (column) independently."""
    s = np.asarray(scores, dtype=np.float64)
    point = iqm(s)
    n, m = s.shape
    if n < 2:
        return point, point, point
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(reps, n, m))
    resampled = np.take_along_axis(np.broadcast_to(s, (reps, n, m)), idx, axis=1)
    k = int(0.25 * n * m)
    flat = np.sort(resampled.reshape(reps, n * m), axis=1)[:, k:n * m - k]
    lo, hi = _interval(flat.mean(axis=1))
    return point, lo, hi


def score_name(rows: Iterable[Row]) -> str:
    """``normalized_return`` where every row has it defined, else ``mean_return`` (raw returns)."""
    return "normalized_return" if all(np.isfinite(r.normalized_return) for r in rows) else "mean_return"


def summarise(rows: Sequence[Row], eps: float, attacks: Sequence[str],
              targets: Sequence[str]) -> tuple[tuple[Summary, ...], tuple[Aggregate, ...]]:
    """Every cell over seeds and draws, and each method's IQM over ``attacks`` at ``eps`` per target."""
    score = score_name(rows)
    cells: dict[tuple, dict[int, dict[int | None, Row]]] = defaultdict(lambda: defaultdict(dict))
    for r in rows:
        cells[(r.method, r.level, r.attack, r.eps, r.target)][r.seed][r.draw] = r
    summary: list[Summary] = []
    per_seed: dict[tuple, dict[int, float]] = {}
    for key, by_seed in cells.items():
        seeds = sorted(by_seed)
        draws = sorted({d for s in seeds for d in by_seed[s]}, key=lambda d: -1 if d is None else d)
        seed_scores = [float(np.mean([getattr(r, score) for r in by_seed[s].values()])) for s in seeds]
        per_seed[key] = dict(zip(seeds, seed_scores))
        lo, hi = bootstrap_mean_ci(seed_scores)
        every = [r for s in seeds for r in by_seed[s].values()]
        draw_means = () if draws == [None] else tuple(
            float(np.mean([getattr(by_seed[s][d], score) for s in seeds if d in by_seed[s]])) for d in draws)
        method, level, attack, e, target = key
        summary.append(Summary(method=method, level=level, attack=attack, eps=e, target=target, seeds=len(seeds),
                               draws=len(draws), score=score, mean=float(np.mean(seed_scores)), ci_low=lo, ci_high=hi,
                               draw_means=draw_means, mean_return=float(np.mean([r.mean_return for r in every])),
                               success_rate=None if every[0].success_rate is None else
                               float(np.mean([r.success_rate for r in every]))))
    aggregates: list[Aggregate] = []
    groups = dict.fromkeys((m, lv) for (m, lv, *_rest) in cells)
    for target in targets:
        for method, level in groups:
            columns = [per_seed.get((method, level, a, eps, target)) for a in attacks]
            if any(c is None for c in columns):
                continue
            seeds = sorted(set.intersection(*(set(c) for c in columns)))
            if not seeds:
                continue
            matrix = np.array([[c[s] for c in columns] for s in seeds])
            point, lo, hi = stratified_bootstrap_iqm(matrix)
            aggregates.append(Aggregate(method=method, level=level, target=target, score=score, iqm=point,
                                        ci_low=lo, ci_high=hi))
    return tuple(summary), tuple(aggregates)
