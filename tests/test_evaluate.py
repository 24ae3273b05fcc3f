"""`runtime.evaluate.run_episodes`: returns, success and the failure modes an adapter flags, per episode."""

from __future__ import annotations

import numpy as np

from runtime.envs.goalgrid import MAIN_REWARD, GoalGridBatch
from runtime.evaluate import RandomDecider, run_episodes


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
