"""Behaviour cloning of a scripted expert, as the pre-training phase of DQfD (Hester et al., 2018): the
paper's food court recipe clones expert demonstrations, then refines the policy with DQN (section 4.2).

One file, top to bottom: the config, the demonstrations, the pre-training loop.

Demonstrations are ``episodes`` expert episodes of the task's own env (``env.expert_actions()`` gives
the expert's action for every env's current state), stored as transitions ``(s, a_E, r, s',
terminated)`` with each observation once, in its own dtype (uint8 frames stay uint8).

Pre-training fits the Q-network on them with DQfD's loss (its eqs. 2-5, without the n-step term)::

    J_E   = mean( max_a [ Q(s, a) + l(a_E, a) ] - Q(s, a_E) ),   l(a_E, a) = margin * [a != a_E]
    y     = r + gamma * (1 - terminated) * max_a' Q_target(s', a')
    J_DQ  = mean( (Q(s, a) - y)^2 )            a: the action executed in s (a_E without noise)
    loss  = J_DQ + margin_weight * J_E

The large-margin term makes the expert's action the greedy one by at least ``margin``; the TD term
gives the Q-values the scale of the task's returns, so DQN's refinement (`runtime.learn.dqn.train_dqn`
with ``init``) starts from a greedy policy that already solves the task instead of logits of arbitrary
scale. ``Q_target`` is copied from ``Q`` every ``target_update_interval`` steps. The refinement keeps
the same loss on demonstration minibatches beside its TD loss (`DemonstrationLoss`, DQfD's
fine-tuning): measured on the gridworld (tests/test_bc.py), plain DQN refinement took a clone from 75%
to 53% success in 4,096 steps, with the demonstration loss it stayed at 73% (82% after 16,384).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from runtime.envs import to_unit_float
from runtime.learn.dqn import Log, MakeEnv
from runtime.policies import build_network


@dataclass(frozen=True)
class BCConfig:
    """Every hyper-parameter of the demonstrations and the pre-training."""

    episodes: int = 64
    """expert episodes recorded (`train(dqn, init = bc, demos = N)` overrides it)"""
    num_envs: int = 16
    """expert episodes run together while recording"""
    noise: float = 0.0
    """probability that a recorded step executes a uniformly random action instead of the expert's
    (DART, Laskey et al. 2017): the state is still labelled with the expert's action, so the clone
    also learns how the expert recovers from states off its own path"""
    updates: int = 3_000
    """gradient steps of pre-training"""
    batch_size: int = 64
    lr: float = 2.5e-4
    margin: float = 0.8
    """DQfD's expert margin l(a_E, a) for a != a_E"""
    margin_weight: float = 1.0
    """lambda_2 of DQfD: the weight of J_E beside the TD loss"""
    target_update_interval: int = 250
    max_grad_norm: float = 10.0


@dataclass(frozen=True)
class Demonstrations:
    """Expert transitions: obs (N + F, *obs_shape) in the space's dtype, each state once (the first N
    are the states acted in, the last F the final states of the episodes); actions (N,) int64 the
    expert's action in each state, taken (N,) int64 the action executed (the expert's, or a random one
    with probability ``noise``), rewards (N,) float32, terminated (N,) bool, next_index (N,) int64 (the
    row of s' in ``obs``)."""

    space: spaces.Box
    obs: np.ndarray
    actions: np.ndarray
    taken: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    next_index: np.ndarray
    episodes: int
    successes: int
    """Recorded episodes that ended with the task done (``info["success"]``)."""
    mean_length: float

    def __len__(self) -> int:
        return len(self.actions)


def record_demonstrations(make_env: MakeEnv, config: BCConfig, rng: np.random.Generator) -> Demonstrations:
    """Run the expert of ``make_env``'s task (its env's ``expert_actions()``) until ``config.episodes``
    episodes have ended (terminated or truncated by the env's step limit); whole episodes only."""
    env = make_env(config.num_envs, rng)
    space = env.single_observation_space
    obs, _ = env.reset()
    n = config.num_envs
    running: list[list[tuple[np.ndarray, int, int, float]]] = [[] for _ in range(n)]
    states: list[np.ndarray] = []
    finals: list[np.ndarray] = []
    actions: list[int] = []
    taken: list[int] = []
    rewards: list[float] = []
    terminated_flags: list[bool] = []
    next_index: list[int] = []
    lengths: list[int] = []
    successes = episodes = 0
    while episodes < config.episodes:
        expert = np.asarray(env.expert_actions(), np.int64)
        executed = expert
        if config.noise > 0:
            random = rng.integers(int(env.single_action_space.n), size=n)
            executed = np.where(rng.random(n) < config.noise, random, expert)
        next_obs, reward, terminated, truncated, info = env.step(executed)
        for j in range(n):
            running[j].append((obs[j].copy(), int(expert[j]), int(executed[j]), float(reward[j])))
            if not (terminated[j] or truncated[j]) or episodes >= config.episodes:
                continue
            episode, running[j] = running[j], []
            first = len(states)
            states += [s for s, _, _, _ in episode]
            actions += [a for _, a, _, _ in episode]
            taken += [a for _, _, a, _ in episode]
            rewards += [r for _, _, _, r in episode]
            terminated_flags += [False] * (len(episode) - 1) + [bool(terminated[j])]
            next_index += list(range(first + 1, first + len(episode)))
            next_index.append(-1 - len(finals))  # resolved below: the episode's final observation
            finals.append(np.asarray(info["final_obs"][j]).copy())
            lengths.append(len(episode))
            successes += bool(info["success"][j])
            episodes += 1
        obs = next_obs
    stored = np.stack(states + finals)
    index = np.array(next_index, np.int64)
    index = np.where(index < 0, len(states) + (-1 - index), index)
    return Demonstrations(space=space, obs=stored, actions=np.array(actions, np.int64),
                          taken=np.array(taken, np.int64), rewards=np.array(rewards, np.float32), terminated=np.array(terminated_flags, bool),
                          next_index=index, episodes=episodes, successes=successes,
                          mean_length=float(np.mean(lengths)))


def margin_loss(q: torch.Tensor, expert: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's J_E: ``mean_b( max_a [Q(s_b, a) + margin * [a != a_E,b]] - Q(s_b, a_E,b) )`` for Q-values
    ``q`` (B, |A|) and expert actions (B,); 0 exactly when every expert action leads by ``margin``."""
    penalty = torch.full_like(q, margin).scatter(1, expert[:, None], 0.0)
    return ((q + penalty).max(dim=1).values - q.gather(1, expert[:, None]).squeeze(1)).mean()


class DemonstrationLoss:
    """DQfD's supervised loss on a fresh minibatch of the demonstrations at each call:
    ``J_DQ + margin_weight * J_E`` (module docstring) for ``(q_network, target_network)``. Pre-training
    minimises it alone; the refinement adds it to DQN's TD loss on the agent's own replay (DQfD's
    fine-tuning, with the demonstrations sampled apart instead of prioritised inside one buffer), so
    the refined policy does not drift from the expert where its own experience says nothing."""

    def __init__(self, demos: Demonstrations, config: BCConfig, gamma: float, seed: int, device: str = "cpu") -> None:
        self.demos, self.config, self.gamma, self.device = demos, config, gamma, device
        self.rng = np.random.default_rng([seed, 2])
        self.actions = torch.from_numpy(demos.actions).to(device)
        self.taken = torch.from_numpy(demos.taken).to(device)
        self.rewards = torch.from_numpy(demos.rewards).to(device)
        self.terminated = torch.from_numpy(demos.terminated.astype(np.float32)).to(device)
        self.last_margin = float("nan")

    def unit(self, rows: np.ndarray) -> torch.Tensor:
        return to_unit_float(self.demos.obs[rows], self.demos.space, self.device)

    def __call__(self, q_network: nn.Module, target_network: nn.Module) -> torch.Tensor:
        idx = self.rng.integers(len(self.demos), size=self.config.batch_size)
        q = q_network(self.unit(idx))
        with torch.no_grad():
            next_q = target_network(self.unit(self.demos.next_index[idx])).max(dim=1).values
            y = self.rewards[idx] + self.gamma * (1.0 - self.terminated[idx]) * next_q
        j_dq = F.mse_loss(q.gather(1, self.taken[idx][:, None]).squeeze(1), y)
        j_e = margin_loss(q, self.actions[idx], self.config.margin)
        self.last_margin = float(j_e.detach())
        return j_dq + self.config.margin_weight * j_e

    def accuracy(self, q_network: nn.Module) -> float:
        """The greedy action's agreement with the expert over every demonstrated state."""
        n = len(self.demos)
        with torch.no_grad():
            agree = sum(int((q_network(self.unit(np.arange(i, min(i + 256, n)))).argmax(dim=1)
                             == self.actions[i:i + 256]).sum()) for i in range(0, n, 256))
        return agree / n


def pretrain(spec: dict[str, Any], demos: Demonstrations, config: BCConfig, gamma: float, seed: int,
             device: str = "cpu", log: Log | None = None, log_rows: int = 20) -> tuple[nn.Module, dict[str, Any]]:
    """Fit a fresh Q-network of ``spec`` to ``demos`` with DQfD's pre-training loss (module docstring).
    Returns the network (eval mode) and an info dict: ``accuracy`` (`DemonstrationLoss.accuracy`),
    ``loss``, ``margin_loss``, ``updates``, ``seconds``."""
    start = time.perf_counter()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        q_network = build_network(spec).to(device)
    target = build_network(spec).to(device)
    target.load_state_dict(q_network.state_dict())
    optimizer = torch.optim.Adam(q_network.parameters(), lr=config.lr)
    objective = DemonstrationLoss(demos, config, gamma, seed, device)
    log_every = max(1, config.updates // log_rows)
    loss = torch.tensor(float("nan"))
    for update in range(config.updates):
        loss = objective(q_network, target)
        optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(q_network.parameters(), config.max_grad_norm)
        optimizer.step()
        if (update + 1) % config.target_update_interval == 0:
            target.load_state_dict(q_network.state_dict())
        if log is not None and ((update + 1) % log_every == 0 or update + 1 == config.updates):
            log(update + 1, {"bc/loss": float(loss.detach()), "bc/margin_loss": objective.last_margin})
    q_network.eval()
    return q_network, {"accuracy": objective.accuracy(q_network), "loss": float(loss.detach()),
                       "margin_loss": objective.last_margin, "updates": config.updates,
                       "seconds": time.perf_counter() - start}
