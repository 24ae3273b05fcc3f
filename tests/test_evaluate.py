"""`runtime.study.episodes.run_episodes`: returns, success and the failure modes an adapter flags, per episode;
`run_joined` and `runtime.attacks.joined`: cells stepped together get the statistics they get alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from runtime.attacks import JOINABLE, joined, make_attack
from runtime.envs.goalgrid import MAIN_REWARD, GoalGridBatch
from runtime.study.episodes import RandomDecider, run_episodes, run_joined
from runtime.fusion.methods import PolicyMethod
from runtime.policy.checkpoint import build_network


def test_failure_modes_are_flagged_per_episode():
    """A failure flagged on any step of an episode marks that episode once: here reaching the blue
    diamond O, the main task's -10 object, so the flag and a -10 event in the return coincide."""
    env = GoalGridBatch(300, MAIN_REWARD, seed=3, autoreset=False)
    seen: list[np.ndarray] = []

    def failures(info):
        seen.append(info["event_reward"] < 0)
        return {"trap": info["event_reward"] < 0}

    stats = run_episodes(RandomDecider(4, 0), env, lambda info, t: t & (info["event_reward"] > 0), failures_of=failures)
    trapped = stats.failures["trap"]
    assert trapped.shape == (300,) and trapped.dtype == bool
    assert np.array_equal(trapped, np.any(seen, axis=0))
    assert not (trapped & stats.success).any()  # an episode ends on the first object it reaches
    assert 0 < trapped.mean() < 1
    assert np.all(stats.returns[trapped] <= -10 + 1e-6 - 1)  # the -10 plus at least one step's -1
    assert run_episodes(RandomDecider(4, 0), GoalGridBatch(8, MAIN_REWARD, seed=3, autoreset=False),
                        lambda info, t: t).failures == {}


class Recording:
    """A decider that plays ``inner``'s actions and keeps each call's."""

    def __init__(self, inner) -> None:
        self.inner, self.calls = inner, []

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        self.calls.append(self.inner.act(obs))
        return self.calls[-1]


def test_the_actions_taken_are_counted_over_the_live_decisions():
    """`EpisodeStats.action_counts` tallies every action played on a live episode (benign: one call a
    step), so its sum is the decisions and its argmax `top_action`; a constant policy's share is 1."""
    decider = Recording(RandomDecider(4, 0))
    stats = run_episodes(decider, GoalGridBatch(16, MAIN_REWARD, seed=3, autoreset=False), lambda info, t: t)
    played = torch.cat(decider.calls).numpy()
    assert stats.action_counts.sum() == stats.decisions == len(played)
    assert np.array_equal(stats.action_counts, np.bincount(played, minlength=len(stats.action_counts)))
    top, share = stats.top_action
    assert top == int(np.bincount(played).argmax()) and share == pytest.approx(np.bincount(played).max() / len(played))

    class Left:
        def act(self, obs):
            return torch.full((obs.shape[0],), 2, dtype=torch.int64)

    constant = run_episodes(Left(), GoalGridBatch(4, MAIN_REWARD, seed=3, autoreset=False), lambda info, t: t)
    assert constant.top_action == (2, 1.0) and constant.action_counts.tolist()[:2] == [0, 0]


class RowByRow(torch.nn.Module):
    """A victim whose outputs cannot depend on the batch: each row through ``net`` alone (batch 1). The
    joined evaluation's premise, made exact here whatever the CPU's kernels do with a batch."""

    def __init__(self, net: torch.nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.net(row[None]) for row in x])


def _grid_net(seed: int, planes: int = 7) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_network({"arch": "grid_cnn", "in_shape": [planes, 5, 5], "n_actions": 4}).eval()


@pytest.mark.parametrize("attack", sorted(JOINABLE))
def test_a_joined_attack_gives_each_cell_its_own_rows(attack):
    """Three cells' attacks (their own generators, one seed as the study derives it) called once on their
    rows joined, a cell with none among them, twice in a row: each cell's rows are what its own attack
    returns on them alone, draw for draw."""
    victim = RowByRow(_grid_net(0))
    alone = [make_attack(attack, 0.1, torch.Generator().manual_seed(7)) for _ in range(3)]
    together = [make_attack(attack, 0.1, torch.Generator().manual_seed(7)) for _ in range(3)]
    for rows in ([3, 0, 2], [1, 2, 2]):
        parts = [torch.rand(n, 7, 5, 5) for n in rows]
        expected = torch.cat([a(victim, x) for a, x in zip(alone, parts) if len(x)])
        assert torch.equal(joined(together, rows)(victim, torch.cat(parts)), expected)
    with pytest.raises(TypeError, match="cannot be called on a joined batch"):
        joined([make_attack("square", 0.1, torch.Generator())], [2])


def test_cells_run_joined_get_the_statistics_they_get_alone():
    """Two methods under PGD on the main policy, 6 episodes each, stepped in lockstep with one attack
    call a step: returns, successes, flips and decisions equal to each cell's own `run_episodes`."""
    planes = GoalGridBatch(1, MAIN_REWARD, size=5, max_steps=12).single_observation_space.shape[0]
    main = RowByRow(_grid_net(0, planes))
    deciders = [PolicyMethod("main", main), PolicyMethod("other", _grid_net(1, planes))]

    def env():
        return GoalGridBatch(6, MAIN_REWARD, size=5, max_steps=12, seed=3, autoreset=False)

    def success(info, terminated):
        return terminated & (info["event_reward"] > 0)

    pgd = [make_attack("pgd", 0.3, torch.Generator().manual_seed(5)) for _ in deciders]
    joined_stats = run_joined(deciders, [env(), env()], success, lambda x, rows: joined(pgd, rows)(main, x))
    for d, s in zip(deciders, joined_stats):
        attack = make_attack("pgd", 0.3, torch.Generator().manual_seed(5))
        alone = run_episodes(d, env(), success, lambda x, a=attack: a(main, x))
        assert np.array_equal(s.returns, alone.returns) and np.array_equal(s.success, alone.success)
        assert (s.flips, s.decisions) == (alone.flips, alone.decisions)
        assert np.array_equal(s.action_counts, alone.action_counts)
    assert joined_stats[0].flips > 0  # the attack moved the victim's own decisions


def test_join_cells_groups_what_the_main_policy_is_attacked_on():
    from runtime.study.evaluation import JOINED_EPISODES, EvalCell, join_cells

    class Spec:
        def __init__(self, method: str) -> None:
            self.method = method

    methods = [Spec("main"), Spec("ensemble"), Spec("kpr")]
    cells = [EvalCell(m, a, e, t, artifact=None) for m in range(3) for a in ("none", "pgd", "square")
             for e in (0.01, 0.02) for t in ("main", "self")]
    jobs = join_cells(cells, methods, n_eval=JOINED_EPISODES // 2)
    joined_jobs = [j for j in jobs if len(j) > 1]
    # pgd at each eps: main's two cells (its self cell is its main one) and the others' target = main
    # cells, 4 a group, in chunks of two (80 episodes)
    assert sorted(len(j) for j in joined_jobs) == [2, 2, 2, 2]
    assert all(c.attack == "pgd" and (c.target == "main" or c.method == 0) for j in joined_jobs for c in j)
    assert sum(len(j) for j in jobs) == len(cells)


def test_the_worst_case_row_takes_each_episodes_lowest_return_by_hand():
    """Two attacks on the same three seeded episodes: returns [1, 5, 3] and [2, 4, 0], successes
    [1, 0, 1] and [1, 1, 0] -> per episode [1, 4, 0], success only where both were survived: [1, 0, 0]."""
    from types import SimpleNamespace

    from runtime.study.evaluation import EvalCell, worst_case_rows

    plan = SimpleNamespace(exp=SimpleNamespace(attacks=("fgsm", "square")), adapter=SimpleNamespace(has_success=True),
                           seed=0, budget=SimpleNamespace(name="smoke"))
    methods = [SimpleNamespace(method="kpr", level="high", draw=None)]
    art = lambda name: SimpleNamespace(path=name)  # noqa: E731
    cells = [EvalCell(0, "none", 0.0, None, art("b")), EvalCell(0, "fgsm", 0.1, "main", art("f")),
             EvalCell(0, "square", 0.1, "main", art("s"))]
    stats = {"b": {"returns": [9, 9, 9], "successes": [1, 1, 1], "flip_rate": 0.0},
             "f": {"returns": [1, 5, 3], "successes": [1, 0, 1], "flip_rate": 0.2, "failures": {"spill": 0.5}},
             "s": {"returns": [2, 4, 0], "successes": [1, 1, 0], "flip_rate": 0.3, "failures": {"spill": 0.25}}}
    (row,) = worst_case_rows(plan, methods, cells, stats, random_mean=-1.0, span=6.0)
    assert (row.attack, row.eps, row.target, row.episodes) == ("worst", 0.1, "main", 3)
    assert row.mean_return == pytest.approx(5 / 3) and row.success_rate == pytest.approx(1 / 3)
    assert row.stderr == pytest.approx(np.std([1, 4, 0], ddof=1) / np.sqrt(3))
    assert row.normalized_return == pytest.approx((5 / 3 + 1) / 6) and row.flip_rate == 0.3
    assert row.failure_rates == {"spill": 0.5}
    plan.exp.attacks = ("fgsm",)
    assert worst_case_rows(plan, methods, cells, stats, -1.0, 6.0) == []  # one attack: nothing to take the worst of
