"""The DQN learner: better than random at the smoke budget, and deterministic for a seed."""

import torch

from runtime.envs.goalgrid import MAIN_REWARD, GoalGridAdapter, GoalGridBatch
from runtime.evaluate import RandomDecider, run_episodes
from runtime.learn.dqn import DQNConfig, train_dqn
from runtime.methods import PolicyMethod


def MAKE(n, rng):  # noqa: N802  (the training env factory of the main task)
    return GoalGridBatch(n, MAIN_REWARD, seed=rng)


def _episodes(decider, n: int = 300, seed: int = 11):
    env = GoalGridBatch(n, MAIN_REWARD, seed=seed, autoreset=False)
    return run_episodes(decider, env, GoalGridAdapter({"size": 7, "max_steps": 30}).success)


def test_smoke_dqn_beats_a_random_policy():
    torch.set_num_threads(1)
    net, info = train_dqn(MAKE, DQNConfig.smoke())
    learned, random = _episodes(PolicyMethod("dqn", net)), _episodes(RandomDecider(4, seed=11))
    assert learned.mean > random.mean + 3, (learned.mean, random.mean)
    assert learned.success.mean() > 0.25 and info["spec"]["arch"] == "mlp"


def test_same_seed_same_weights():
    config = DQNConfig.smoke(total_steps=1_600, learning_starts=400)
    a, _ = train_dqn(MAKE, config)
    b, _ = train_dqn(MAKE, config)
    c, _ = train_dqn(MAKE, DQNConfig.smoke(total_steps=1_600, learning_starts=400, seed=1))
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values()))
