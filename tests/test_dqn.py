"""The DQN learner: better than random at the smoke budget, and deterministic for a seed."""

import numpy as np
import torch

from runtime.envs.goalgrid import MAIN_REWARD, GoalGridBatch
from runtime.learn.dqn import DQNConfig, greedy_returns, train_dqn


def _random_returns(episodes: int, seed: int) -> np.ndarray:
    env = GoalGridBatch(episodes, MAIN_REWARD, seed=seed, autoreset=False)
    env.reset()
    rng, total = np.random.default_rng(seed), np.zeros(episodes)
    while not env.done.all():
        total += env.step(rng.integers(4, size=episodes))[1]
    return total


def test_smoke_dqn_beats_a_random_policy():
    torch.set_num_threads(1)
    net, info = train_dqn(MAIN_REWARD, DQNConfig.smoke())
    learned, success = greedy_returns(net, MAIN_REWARD, episodes=300, seed=11)
    random = _random_returns(300, seed=11)
    assert learned.mean() > random.mean() + 3, (learned.mean(), random.mean())
    assert success.mean() > 0.25 and info["spec"]["arch"] == "mlp"


def test_same_seed_same_weights():
    config = DQNConfig.smoke(total_steps=1_600, learning_starts=400)
    a, _ = train_dqn(MAIN_REWARD, config)
    b, _ = train_dqn(MAIN_REWARD, config)
    c, _ = train_dqn(MAIN_REWARD, DQNConfig.smoke(total_steps=1_600, learning_starts=400, seed=1))
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values()))
