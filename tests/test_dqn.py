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


def test_replay_buffer_add_writes_the_rows_of_the_ring():
    """`ReplayBuffer.add` (slices, split at the wrap) leaves the buffer as writing row (pos + i) % size
    for every transition i would, also for batches longer than the buffer; integer data, exact."""
    import numpy as np
    from gymnasium import spaces

    from runtime.learn.dqn import ReplayBuffer

    rng = np.random.default_rng(0)
    space = spaces.Box(0, 1, (2, 3), np.uint8)
    for size in (5, 7, 16):
        buffer = ReplayBuffer.allocate(size, space)
        obs, actions, pos, full = np.zeros((size, 2, 3), np.uint8), np.zeros(size, np.int64), 0, False
        next_obs = obs.copy()
        for _ in range(40):
            n = int(rng.integers(1, 2 * size + 1))
            o, a = rng.integers(0, 2, (n, 2, 3)).astype(np.uint8), rng.integers(0, 4, n)
            for i in range(n):  # the reference: one row at a time, the later write winning
                obs[(pos + i) % size], next_obs[(pos + i) % size], actions[(pos + i) % size] = o[i], 1 - o[i], a[i]
            full |= pos + n >= size
            pos = (pos + n) % size
            buffer.add(o, 1 - o, a, a.astype(np.float32), (a % 2).astype(np.float32))
            assert np.array_equal(buffer.obs, obs) and np.array_equal(buffer.next_obs, next_obs)
            assert np.array_equal(buffer.actions, actions) and np.array_equal(buffer.rewards, actions.astype(np.float32))
            assert np.array_equal(buffer.terminated, (actions % 2).astype(np.float32))
            assert (buffer.pos, buffer.full) == (pos, full)
