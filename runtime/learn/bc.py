"""Behaviour cloning of a scripted expert, the first half of the paper's food court recipe (section
4.2: the policies are cloned from demonstrations, then refined with DQN).

One file, top to bottom: the config, the demonstrations, the pre-training loop.

Demonstrations are expert episodes of the task's own env (``env.expert_actions()`` gives the expert's
action for every env's current state), stored as labelled states ``(s, a_E, a)``, each observation
once, in its own dtype (uint8 frames stay uint8); ``a_E`` is the expert's label, ``a`` the action
executed (the expert's, a random one with DART's ``noise``, or the clone's own in a DAgger round).
Rewards and successors are not kept: neither loss below uses them.

Pre-training fits the Q-network's outputs, read as logits, to the expert's labels::

    J_BC = mean_b( -log softmax(Q(s_b))[a_E,b] )                  (cross-entropy)

then runs ``dagger_rounds`` rounds of DAgger (Ross et al., 2011): the clone acts greedily for
``dagger_episodes`` episodes, the expert labels every state it visited, those states join the data
and ``dagger_updates`` more steps fit the union. Cloning alone meets only the expert's own states, so a
clone that errs once is off its data for the rest of the episode (measured on the food court at 64 px:
100% of the demonstrated labels fitted, 62% of the episodes completed); DAgger's states are where the
clone goes.

The refinement (`runtime.learn.dqn.train_dqn` with ``init``) keeps ``demo_weight * J_BC`` on fresh
minibatches of the demonstrations beside DQN's TD loss (`DemonstrationLoss`, DQfD's supervised term
during fine-tuning, Hester et al. 2018), so the refined policy does not drift from the expert where
its own experience says nothing. DQfD's large-margin loss and TD term on the demonstrations were
this module's first pre-training loss; they fitted 66.6% of the food court's expert labels at 128 px
(the TD term pulls the Q-values of actions one wasted step apart to within ~0.5 of each other, under
the margin of 0.8) and the clone completed no episode.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from runtime.envs import to_unit_float
from runtime.learn.common import MakeEnv
from runtime.policy.checkpoint import build_network


@dataclass(frozen=True)
class BCConfig:
    """Every hyper-parameter of the demonstrations, the pre-training and the supervised term of the
    refinement."""

    episodes: int = 64
    """expert episodes recorded (`train(dqn, init = bc, demos = N)` overrides it)"""
    num_envs: int = 16
    """episodes run together while recording"""
    noise: float = 0.0
    """probability that a recorded expert step executes a uniformly random action instead of the
    expert's (DART, Laskey et al. 2017): the state is still labelled with the expert's action"""
    updates: int = 3_000
    """gradient steps of pre-training on the expert's episodes"""
    dagger_rounds: int = 0
    """DAgger rounds after them (module docstring)"""
    dagger_episodes: int = 16
    """episodes the clone plays in each round"""
    dagger_updates: int = 1_000
    """gradient steps on the union after each round"""
    batch_size: int = 64
    lr: float = 1e-3
    demo_weight: float = 10.0
    """weight of J_BC beside DQN's TD loss in the refinement: measured on the food court at 64 px (a
    clone completing 89% of 100 seeded episodes, 8,000 refinement steps), weight 1 left 20%, 3 left
    52%, 10 kept 89% (docs/environments/foodcourt.md)"""
    max_grad_norm: float = 10.0


@dataclass(frozen=True)
class Demonstrations:
    """Labelled states: obs (N, *obs_shape) in the space's dtype, actions (N,) int64 the expert's action
    in each state, taken (N,) int64 the action executed there. ``episodes`` and ``successes`` count the
    expert's own episodes (``info["success"]``), ``mean_length`` their mean length; ``dagger_states``
    of the N states were visited by the clone (DAgger) rather than the expert."""

    space: spaces.Box
    obs: np.ndarray
    actions: np.ndarray
    taken: np.ndarray
    episodes: int
    successes: int
    mean_length: float
    dagger_states: int = 0

    def __len__(self) -> int:
        return len(self.actions)

    def joined(self, visited: Demonstrations) -> Demonstrations:
        """These demonstrations and a DAgger round's ``visited`` states, labelled by the same expert."""
        return dataclasses.replace(self, obs=np.concatenate([self.obs, visited.obs]),
                                   actions=np.concatenate([self.actions, visited.actions]),
                                   taken=np.concatenate([self.taken, visited.taken]),
                                   dagger_states=self.dagger_states + len(visited))


Actor = Callable[[np.ndarray], np.ndarray]
"""A batch of observations (n, *obs_shape) -> the actions (n,) to execute."""


def record_demonstrations(make_env: MakeEnv, config: BCConfig, rng: np.random.Generator,
                          actor: Actor | None = None, episodes: int | None = None) -> Demonstrations:
    """Run ``episodes`` (default ``config.episodes``) whole episodes of ``make_env``'s task, labelling
    every state with its env's expert action (``expert_actions()``). The executed action is the
    expert's (with DART's ``config.noise``), or ``actor``'s where one is given (a DAgger round)."""
    env = make_env(config.num_envs, rng)
    target = config.episodes if episodes is None else episodes
    obs, _ = env.reset()
    n = config.num_envs
    running: list[list[tuple[np.ndarray, int, int]]] = [[] for _ in range(n)]
    kept: list[tuple[np.ndarray, int, int]] = []
    lengths: list[int] = []
    successes = done = 0
    while done < target:
        expert = np.asarray(env.expert_actions(), np.int64)
        if actor is not None:
            executed = np.asarray(actor(obs), np.int64)
        elif config.noise > 0:
            random = rng.integers(int(env.single_action_space.n), size=n)
            executed = np.where(rng.random(n) < config.noise, random, expert)
        else:
            executed = expert
        next_obs, _, terminated, truncated, info = env.step(executed)
        for j in range(n):
            running[j].append((obs[j].copy(), int(expert[j]), int(executed[j])))
            if (terminated[j] or truncated[j]) and done < target:
                kept += running[j]
                lengths.append(len(running[j]))
                successes += bool(info["success"][j])
                done += 1
            if terminated[j] or truncated[j]:
                running[j] = []
        obs = next_obs
    return Demonstrations(space=env.single_observation_space, obs=np.stack([s for s, _, _ in kept]),
                          actions=np.array([a for _, a, _ in kept], np.int64),
                          taken=np.array([a for _, _, a in kept], np.int64), episodes=done,
                          successes=successes, mean_length=float(np.mean(lengths)))


class DemonstrationLoss:
    """J_BC (module docstring) on a fresh minibatch of the demonstrations at each call, times
    ``weight``, for ``(q_network, target_network)`` (the target is unused: the signature of
    `runtime.learn.dqn.train_dqn`'s ``extra_loss``)."""

    def __init__(self, demos: Demonstrations, config: BCConfig, seed: int, device: str = "cpu",
                 weight: float | None = None) -> None:
        self.demos, self.config, self.device = demos, config, device
        self.weight = config.demo_weight if weight is None else weight
        self.rng = np.random.default_rng([seed, 2])
        self.actions = torch.from_numpy(demos.actions).to(device)

    def unit(self, rows: np.ndarray) -> torch.Tensor:
        return to_unit_float(self.demos.obs[rows], self.demos.space, self.device)

    def __call__(self, q_network: nn.Module, target_network: nn.Module | None = None) -> torch.Tensor:
        idx = self.rng.integers(len(self.demos), size=self.config.batch_size)
        return self.weight * F.cross_entropy(q_network(self.unit(idx)), self.actions[idx])

    def accuracy(self, q_network: nn.Module) -> float:
        """The greedy action's agreement with the expert over every labelled state."""
        n = len(self.demos)
        with torch.no_grad():
            agree = sum(int((q_network(self.unit(np.arange(i, min(i + 256, n)))).argmax(dim=1)
                             == self.actions[i:i + 256]).sum()) for i in range(0, n, 256))
        return agree / n

    def get_state(self) -> dict[str, Any]:
        """The minibatch sampler's state, for the refinement's resume file."""
        return self.rng.bit_generator.state

    def set_state(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state


def greedy_actor(q_network: nn.Module, space: spaces.Box, device: str = "cpu") -> Actor:
    """The greedy policy of ``q_network`` on raw observations of ``space``."""
    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return q_network(to_unit_float(obs, space, device)).argmax(dim=1).cpu().numpy()
    return act


def pretrain(spec: dict[str, Any], make_env: MakeEnv, config: BCConfig, seed: int, device: str = "cpu"
             ) -> tuple[nn.Module, Demonstrations, dict[str, Any]]:
    """Record the expert's demonstrations of ``make_env``'s task (their own generator, from ``seed``),
    fit a fresh Q-network of ``spec`` to them with J_BC, then run the DAgger rounds (module docstring).

    Returns the network (eval mode), every labelled state (for the refinement's `DemonstrationLoss`)
    and an info dict: ``accuracy`` (on every labelled state), ``clone_success`` (the fraction of each
    DAgger round's episodes that the clone completed, one per round), ``demos``, ``demo_steps``,
    ``expert_success``, ``expert_length``, ``updates``, ``seconds``."""
    start = time.perf_counter()
    rng = np.random.default_rng([seed, 1])
    demos = record_demonstrations(make_env, config, rng)
    expert = {"demos": demos.episodes, "demo_steps": len(demos), "expert_success": demos.successes / demos.episodes,
              "expert_length": demos.mean_length}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        q_network = build_network(spec).to(device)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=config.lr)
    clone_success: list[float] = []
    updates = 0

    def fit(steps: int) -> float:
        nonlocal updates
        objective = DemonstrationLoss(demos, config, seed + updates, device, weight=1.0)
        q_network.train()
        loss = torch.tensor(float("nan"))
        for _ in range(steps):
            loss = objective(q_network)
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(q_network.parameters(), config.max_grad_norm)
            optimizer.step()
        updates += steps
        q_network.eval()
        return float(loss.detach())

    loss = fit(config.updates)
    for _ in range(config.dagger_rounds):
        visited = record_demonstrations(make_env, config, rng, greedy_actor(q_network, demos.space, device),
                                        config.dagger_episodes)
        clone_success.append(visited.successes / visited.episodes)
        demos = demos.joined(visited)
        loss = fit(config.dagger_updates)
    accuracy = DemonstrationLoss(demos, config, seed, device).accuracy(q_network)
    return q_network, demos, {"accuracy": accuracy, "loss": loss, "clone_success": clone_success,
                              "updates": updates, "seconds": time.perf_counter() - start, **expert}
