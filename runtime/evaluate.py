"""Episodes of a method in the benign or the attacked environment.

The attacker perturbs every observation before the agent sees it (paper section 2): the method acts on
``attack(obs)``, the environment moves on the true state. Under ``target = main`` (the paper) the
perturbation is computed on the main policy and fed to every method.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np
import torch
from torch import Tensor

from gymnasium.vector import VectorEnv

from runtime.envs import to_unit_float


class Decider(Protocol):
    def act(self, obs: Tensor) -> Tensor: ...


@dataclass(frozen=True)
class EpisodeStats:
    returns: np.ndarray
    """(episodes,) float: the main task's return of each episode."""
    success: np.ndarray
    """(episodes,) bool: the episode ended on the target."""
    flips: int
    """Decisions the attack changed (the attacked action differs from the clean one)."""
    decisions: int
    failures: dict[str, np.ndarray] = field(default_factory=dict)
    """Per failure mode (`runtime.envs.EnvAdapter.failure_modes`), (episodes,) bool: it happened."""

    @property
    def mean(self) -> float:
        return float(self.returns.mean())

    @property
    def stderr(self) -> float:
        n = len(self.returns)
        return float(self.returns.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0

    @property
    def flip_rate(self) -> float:
        return self.flips / self.decisions if self.decisions else 0.0


def run_episodes(
    decider: Decider,
    env: VectorEnv,
    success_of: Callable[[dict, np.ndarray], np.ndarray],
    attack: Callable[[Tensor], Tensor] | None = None,
    device: str = "cpu",
    failures_of: Callable[[dict], dict[str, np.ndarray]] | None = None,
) -> EpisodeStats:
    """Run every episode of a non-autoreset ``env`` batch (its ``done`` says which have ended) to its
    end with ``decider``; ``success_of(info, terminated)`` says which episodes ended in success
    (`runtime.envs.EnvAdapter.success`).

    With an ``attack``, the decider sees ``attack(obs)``; the decisions it would have taken on the clean
    observations are computed too, to count the flips. ``failures_of(info)`` (the adapter's
    `failures`) flags, per step, the failure modes each episode ran into.
    """
    obs, _ = env.reset()
    n, space = env.num_envs, env.single_observation_space
    returns = np.zeros(n, np.float64)
    success = np.zeros(n, bool)
    flips = decisions = 0
    actions = np.zeros(n, np.int64)
    failures: dict[str, np.ndarray] = {}
    while not env.done.all():
        live = np.flatnonzero(~env.done)  # finished episodes ignore their action: decide for the rest only
        x = to_unit_float(obs[live], space, device)
        if attack is None:
            chosen = decider.act(x)
        else:
            chosen = decider.act(attack(x))
            flips += int((chosen != decider.act(x)).sum())
        decisions += len(live)
        actions[live] = chosen.cpu().numpy()
        obs, rewards, terminated, _, info = env.step(actions)
        returns += rewards
        success |= success_of(info, terminated)
        for name, flags in (failures_of(info) if failures_of is not None else {}).items():
            failures[name] = failures.get(name, np.zeros(n, bool)) | flags
    return EpisodeStats(returns=returns, success=success, flips=flips, decisions=decisions, failures=failures)


class RandomDecider:
    """Uniformly random actions from its own generator: the floor of the normalised return."""

    def __init__(self, n_actions: int, seed: int):
        self.n_actions = n_actions
        self.generator = torch.Generator().manual_seed(seed)

    def act(self, obs: Tensor) -> Tensor:
        return torch.randint(self.n_actions, (obs.shape[0],), generator=self.generator).to(obs.device)
