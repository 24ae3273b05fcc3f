"""Across-seed statistics (`runtime.report.stats`): the interquartile mean, bootstrap intervals, and the
summary of a study's rows over seeds and draws, against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.results import Row
from runtime.report.stats import bootstrap_mean_ci, iqm, retention_interval, stratified_bootstrap_iqm, summarise


def test_iqm_drops_a_quarter_at_each_end():
    assert iqm(np.array([1.0, 2.0, 3.0, 100.0])) == pytest.approx(2.5)
    assert iqm(np.arange(1.0, 9.0)) == pytest.approx(4.5)  # 3, 4, 5, 6
    assert iqm(np.array([5.0, -1.0, 2.0])) == pytest.approx(2.0)  # n = 3: nothing dropped, the mean
    assert iqm(np.array([[1.0, 9.0], [4.0, 2.0]])) == pytest.approx(3.0)  # all entries: 2 and 4


def test_retention_by_hand():
    """Constant returns: the ratio of the means, and the interval is that point; a benign mean of 0 keeps
    nothing (NaN, not a division by zero); spread returns give an interval around the point, which the
    resampled means bound (all benign episodes at 2 and all attacked at 4: 2.0 at most)."""
    assert retention_interval([4.0, 4.0], [1.0, 1.0]) == (0.25, 0.25, 0.25)
    assert all(math.isnan(x) for x in retention_interval(np.zeros(3), np.ones(3)))
    assert all(math.isnan(x) for x in retention_interval([], [1.0]))
    point, lo, hi = retention_interval([2.0, 4.0, 6.0], [0.0, 2.0, 4.0])
    assert point == pytest.approx(0.5) and 0.0 <= lo < 0.5 < hi <= 2.0


def test_bootstrap_interval_of_one_or_equal_scores_is_a_point():
    assert bootstrap_mean_ci([0.7]) == (0.7, 0.7)
    lo, hi = bootstrap_mean_ci([0.25] * 5)
    assert lo == pytest.approx(0.25) and hi == pytest.approx(0.25)


def test_bootstrap_interval_holds_the_mean_and_covers_it_about_95_percent_of_the_time():
    rng = np.random.default_rng(1)
    covered = 0
    trials = 300
    for _ in range(trials):
        x = rng.normal(0.0, 1.0, size=10)
        lo, hi = bootstrap_mean_ci(x, reps=1000)
        assert lo <= x.mean() <= hi
        covered += lo <= 0.0 <= hi
    assert 0.84 <= covered / trials <= 0.98  # the percentile bootstrap at n = 10 covers ~91%


def test_stratified_bootstrap_resamples_seeds_within_each_attack():
    # Every attack's seeds agree: resampling seeds inside an attack changes nothing, so the interval is the
    # point itself (pooling the strata before resampling would not keep it so).
    scores = np.array([[0.1, 0.5, 0.9, 0.3]] * 3)
    point, lo, hi = stratified_bootstrap_iqm(scores)
    assert point == pytest.approx(iqm(scores)) == pytest.approx(0.4)
    assert lo == pytest.approx(point) and hi == pytest.approx(point)
    noisy = scores + np.array([[0.0], [0.2], [-0.2]])
    point, lo, hi = stratified_bootstrap_iqm(noisy)
    assert lo < point < hi


def _row(method, attack, seed, value, level=None, draw=None, target=None):
    return Row(method=method, level=level, draw=draw, attack=attack, eps=0.0 if attack == "none" else 0.02,
               target=target, episodes=10, mean_return=10 * value, stderr=0.1, success_rate=value,
               normalized_return=value, flip_rate=0.0, seed=seed, budget="smoke")


def test_summary_averages_draws_within_a_seed_then_seeds():
    rows = [
        _row("kpr", "none", 0, 0.2, "low", 0), _row("kpr", "none", 0, 0.6, "low", 1),
        _row("kpr", "none", 1, 0.4, "low", 0), _row("kpr", "none", 1, 1.0, "low", 1),
        _row("main", "none", 0, 1.0), _row("main", "none", 1, 1.0),
        _row("main", "fgsm", 0, 0.3, target="main"), _row("main", "fgsm", 1, 0.5, target="main"),
    ]
    summary, aggregates = summarise(rows, 0.02, ["fgsm"], ["main"])
    low = next(c for c in summary if c.method == "kpr")
    assert (low.seeds, low.draws, low.score) == (2, 2, "normalized_return")
    assert low.mean == pytest.approx((0.4 + 0.7) / 2)  # seed 0: (0.2 + 0.6) / 2, seed 1: (0.4 + 1.0) / 2
    assert low.draw_means == pytest.approx((0.3, 0.8))  # draw 0 over seeds, draw 1 over seeds
    assert low.ci_low <= low.mean <= low.ci_high
    assert low.mean_return == pytest.approx(5.5)
    (agg,) = aggregates  # kpr at level low has no fgsm cell: no aggregate
    assert (agg.method, agg.target) == ("main", "main") and agg.iqm == pytest.approx(0.4)


def test_summary_falls_back_to_raw_returns_where_normalisation_is_undefined():
    rows = [_row("main", "none", 0, 1.0), _row("main", "none", 1, 1.0).model_copy(update={"normalized_return": float("nan")})]
    (main,), _ = summarise(rows, 0.02, [], [])
    assert main.score == "mean_return" and main.mean == pytest.approx(10.0)
