"""Behaviour cloning (`runtime.learn.bc`): J_BC by hand, demonstrations labelled by the expert whoever
acts, DAgger's rounds, and a cloned Q-network that acts as its expert and keeps it while refined."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from runtime.envs.goalgrid import MAIN_REWARD, GoalGridBatch
from runtime.study.episodes import RandomDecider, run_episodes
from gymnasium import spaces
from torch import nn

from runtime.learn.bc import BCConfig, Demonstrations, DemonstrationLoss, greedy_actor, pretrain, record_demonstrations
from runtime.learn.dqn import DQNConfig, train_dqn
from runtime.fusion.methods import PolicyMethod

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


def test_demonstration_loss_is_weighted_cross_entropy_by_hand():
    """Float observations pass to the network as they are, so with an identity network the states are
    the logits: J_BC of [1, 2, 0] and [3, 2, 0], both labelled 0, times the weight."""
    space = spaces.Box(-10, 10, (3,), np.float32)
    obs = np.array([[1.0, 2.0, 0.0], [3.0, 2.0, 0.0]], np.float32)
    demos = Demonstrations(space=space, obs=obs, actions=np.array([0, 0]), taken=np.array([0, 0]),
                           episodes=1, successes=1, mean_length=2.0)
    loss = DemonstrationLoss(demos, BCConfig(batch_size=4_000), seed=0, weight=2.5)
    lse = [math.log(math.exp(1) + math.exp(2) + 1), math.log(math.exp(3) + math.exp(2) + 1)]
    per_state = [lse[0] - 1.0, lse[1] - 3.0]
    # 4,000 uniform draws of the two rows: the mean lies within 5 standard errors of the midpoint
    spread = abs(per_state[0] - per_state[1]) / 2
    assert abs(float(loss(nn.Identity())) / 2.5 - sum(per_state) / 2) <= 5 * spread / math.sqrt(4_000)
    assert loss.accuracy(nn.Identity()) == 0.5  # the greedy actions are 1 and 0


def test_demonstrations_are_labelled_by_the_expert_whoever_acts():
    config = BCConfig(episodes=12, num_envs=4)
    demos = record_demonstrations(MAKE, config, np.random.default_rng(0))
    assert demos.episodes == 12 and demos.successes >= 10  # the greedy expert reaches the star
    assert demos.obs.dtype == np.uint8 and len(demos.obs) == len(demos) == round(12 * demos.mean_length)
    assert np.array_equal(demos.taken, demos.actions)
    # the clone of a network that always moves up: it executes 0, the labels stay the expert's
    visited = record_demonstrations(MAKE, config, np.random.default_rng(0), actor=lambda obs: np.zeros(len(obs)),
                                    episodes=4)
    assert visited.episodes == 4 and (visited.taken == 0).all() and len(set(visited.actions)) > 1
    joined = demos.joined(visited)
    assert len(joined) == len(demos) + len(visited) and joined.dagger_states == len(visited)
    assert joined.episodes == demos.episodes  # the expert's own episodes only


@pytest.mark.slow
def test_a_cloned_network_acts_as_its_expert_and_keeps_it_while_refined():
    """Cloned from 1,000 expert episodes and one DAgger round, the greedy Q-network reaches the star far
    more often than a random policy on unseen layouts (measured: 90% against 20%); DQN refinement with
J_BC beside TD keeps most of it (measured 82% after 4,096 steps)."""
    torch.set_num_threads(1)
    config = BCConfig(episodes=1_000, num_envs=64, updates=1_500, dagger_rounds=1, dagger_episodes=64,
                      dagger_updates=500, batch_size=128)
    dqn = DQNConfig.smoke(total_steps=4_096, num_envs=16, learning_starts=512, start_e=0.05, end_e=0.01)
    spec = dqn.network_spec((13, 7, 7), 4)
    net, demos, info = pretrain(spec, MAKE, config, seed=0)
    assert info["accuracy"] >= 0.9  # the expert's actions on the labelled states are fitted
    assert info["updates"] == 2_000 and len(info["clone_success"]) == 1 and demos.dagger_states > 0
    assert len(demos) == info["demo_steps"] + demos.dagger_states

    def success(decider) -> float:
        env = ExpertGrid(500, MAIN_REWARD, seed=5, autoreset=False)
        env.reset()
        return float(run_episodes(decider, env, lambda info, terminated: terminated & (info["event_reward"] > 0)).success.mean())

    cloned, random = success(PolicyMethod("bc", net)), success(RandomDecider(4, 0))
    assert cloned >= 0.75 and random <= 0.35
    refined, _ = train_dqn(MAKE, dqn, init=net, extra_loss=DemonstrationLoss(demos, config, seed=0))
    assert not all(torch.equal(a, b) for a, b in zip(refined.state_dict().values(), net.state_dict().values()))
    assert success(PolicyMethod("refined", refined)) >= 0.7
    actor = greedy_actor(refined, spaces.Box(0, 1, (13, 7, 7), np.uint8))
    obs = demos.obs[:64]
    with torch.no_grad():
        assert np.array_equal(actor(obs), refined(torch.from_numpy(obs).float()).argmax(1).numpy())


def test_dart_noise_executes_random_actions_and_keeps_the_expert_labels():
    """With noise p the executed action is random on about p * 3/4 of the steps (a random action
    equals the expert's a quarter of the time) and every label is the expert's (noise 0: they
    coincide)."""
    demos = record_demonstrations(MAKE, BCConfig(episodes=200, num_envs=16, noise=0.5), np.random.default_rng(2))
    differ = float(np.mean(demos.taken != demos.actions))
    assert 0.25 < differ < 0.5
    clean = record_demonstrations(MAKE, BCConfig(episodes=8, num_envs=4), np.random.default_rng(2))
    assert np.array_equal(clean.taken, clean.actions)
