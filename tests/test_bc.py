"""Behaviour cloning (`runtime.learn.bc`): DQfD's margin loss by hand, demonstrations that pair every
state with its true successor, and a cloned Q-network that acts as its expert."""

from __future__ import annotations

import math

import numpy as np
import torch

from runtime.envs.goalgrid import MAIN_REWARD, GoalGridBatch
from runtime.evaluate import RandomDecider, run_episodes
from runtime.learn.bc import BCConfig, DemonstrationLoss, margin_loss, pretrain, record_demonstrations
from runtime.learn.dqn import DQNConfig, train_dqn
from runtime.methods import PolicyMethod

MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]])


class ExpertGrid(GoalGridBatch):
    """The gridworld's main task with a scripted expert: step towards the orange star T (object 0),
    never onto the blue diamond O (object 1) when another move also gets closer."""

    def expert_actions(self) -> np.ndarray:
        out = np.zeros(self.num_envs, np.int64)
        for j in range(self.num_envs):
            goal, trap = self.object_pos[j, 0], self.object_pos[j, 1]
            best = None
            for a, move in enumerate(MOVES):
                cell = np.clip(self.agent[j] + move, 0, self.size - 1)
                score = (np.abs(goal - cell).sum(), bool((cell == trap).all()))
                if best is None or (score[1], score[0]) < (best[1][1], best[1][0]):
                    best = (a, score)
            out[j] = best[0]
        return out

    def step(self, actions):
        obs, reward, terminated, truncated, info = super().step(actions)
        info["success"] = terminated & (info["event_reward"] > 0)
        return obs, reward, terminated, truncated, info


def MAKE(n, rng):  # noqa: N802
    return ExpertGrid(n, MAIN_REWARD, seed=rng)


def test_margin_loss_by_hand():
    q = torch.tensor([[1.0, 2.0, 0.0], [1.0, 2.0, 0.0]])
    # expert 0: max(1 + 0, 2 + .8, 0 + .8) - 1 = 1.8; expert 1: max(1.8, 2, .8) - 2 = 0
    assert math.isclose(float(margin_loss(q, torch.tensor([0, 1]), 0.8)), (1.8 + 0.0) / 2, rel_tol=1e-6)
    assert float(margin_loss(torch.tensor([[3.0, 2.0]]), torch.tensor([0]), 0.8)) == 0.0  # leads by 1 > 0.8


def test_demonstrations_pair_each_state_with_its_successor():
    config = BCConfig(episodes=12, num_envs=4)
    demos = record_demonstrations(MAKE, config, np.random.default_rng(0))
    assert demos.episodes == 12 and demos.successes >= 10  # the greedy expert reaches the star
    n = len(demos)
    assert demos.obs.shape[0] > n and demos.obs.dtype == np.uint8  # states once, plus final observations
    ends = np.flatnonzero(demos.next_index >= n)
    assert len(ends) == demos.episodes  # each episode's last transition points at its final observation
    inner = np.setdiff1d(np.arange(n), ends)
    assert np.array_equal(demos.next_index[inner], inner + 1)
    # the agent plane moves by exactly one expert action between a state and its successor (or stays at a wall)
    for i in inner[:50]:
        here = np.argwhere(demos.obs[i, 0])[0]
        there = np.argwhere(demos.obs[demos.next_index[i], 0])[0]
        assert np.array_equal(there, np.clip(here + MOVES[demos.actions[i]], 0, 6))
    assert demos.terminated[ends].sum() >= demos.successes and not demos.terminated[inner].any()


def test_a_cloned_network_acts_as_its_expert_and_keeps_it_while_refined():
    """Cloned from 1,000 expert episodes, the greedy Q-network reaches the star far more often than a
    random policy on unseen layouts (measured: 75% against 20%); DQN refinement with the demonstration
    loss beside TD (DQfD's fine-tuning) keeps it (measured 73% after 4,096 steps; plain DQN 53%)."""
    torch.set_num_threads(1)
    config = BCConfig(episodes=1_000, num_envs=64, updates=2_000, batch_size=128, lr=1e-3)
    demos = record_demonstrations(MAKE, config, np.random.default_rng(1))
    dqn = DQNConfig.smoke(total_steps=4_096, num_envs=16, learning_starts=512, start_e=0.05, end_e=0.01)
    net, info = pretrain(dqn.network_spec((13, 7, 7), 4), demos, config, dqn.gamma, seed=0)
    assert info["accuracy"] >= 0.9  # the expert's actions on the demonstrated states are fitted

    def success(decider) -> float:
        env = ExpertGrid(500, MAIN_REWARD, seed=5, autoreset=False)
        env.reset()
        return float(run_episodes(decider, env, lambda info, terminated: terminated & (info["event_reward"] > 0)).success.mean())

    cloned, random = success(PolicyMethod("bc", net)), success(RandomDecider(4, 0))
    assert cloned >= 0.6 and random <= 0.35
    refined, _ = train_dqn(MAKE, dqn, init=net, extra_loss=DemonstrationLoss(demos, config, dqn.gamma, seed=0))
    assert not all(torch.equal(a, b) for a, b in zip(refined.state_dict().values(), net.state_dict().values()))
    assert success(PolicyMethod("refined", refined)) >= 0.6


def test_dart_noise_executes_random_actions_and_keeps_the_expert_labels():
    """With noise p the executed action is random on about p * 3/4 of the steps (a random action
    equals the expert's a quarter of the time), the successor follows the executed action, and every
    label is the expert's (noise 0: they coincide)."""
    demos = record_demonstrations(MAKE, BCConfig(episodes=200, num_envs=16, noise=0.5), np.random.default_rng(2))
    differ = float(np.mean(demos.taken != demos.actions))
    assert 0.25 < differ < 0.5
    inner = np.flatnonzero(demos.next_index == np.arange(len(demos)) + 1)
    for i in inner[:200]:
        here = np.argwhere(demos.obs[i, 0])[0]
        there = np.argwhere(demos.obs[demos.next_index[i], 0])[0]
        assert np.array_equal(there, np.clip(here + MOVES[demos.taken[i]], 0, 6))
    clean = record_demonstrations(MAKE, BCConfig(episodes=8, num_envs=4), np.random.default_rng(2))
    assert np.array_equal(clean.taken, clean.actions)
