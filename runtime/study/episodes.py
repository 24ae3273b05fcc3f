"""Episodes of a method in the benign or the attacked environment.

The attacker perturbs every observation before the agent sees it (paper section 2): the method acts on
``attack(obs)``, the environment moves on the true state. Under ``target = main`` (the paper) the
perturbation is computed on the main policy and fed to every method.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from collections.abc import Sequence
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from gymnasium.vector import VectorEnv

from runtime.envs import to_unit_float
from runtime.policy.decider import Decider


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
    action_counts: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """(n,) int: how many of the decisions took action ``i`` (the action taken, on what the method saw);
    ``n`` is one past the largest action taken."""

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

    @property
    def top_action(self) -> tuple[int, float]:
        """The action taken most often and the share of the decisions that took it ((0, 0.0) without any)."""
        if not self.decisions:
            return 0, 0.0
        top = int(self.action_counts.argmax())
        return top, float(self.action_counts[top]) / self.decisions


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
    perturb = None if attack is None else (lambda x, rows: attack(x))
    return run_joined([decider], [env], success_of, perturb, device, failures_of)[0]


def run_joined(
    deciders: Sequence[Decider],
    envs: Sequence[VectorEnv],
    success_of: Callable[[dict, np.ndarray], np.ndarray],
    perturb: Callable[[Tensor, list[int]], Tensor] | None = None,
    device: str = "cpu",
    failures_of: Callable[[dict], dict[str, np.ndarray]] | None = None,
) -> list[EpisodeStats]:
    """`run_episodes` for several cells in lockstep: cell ``k`` is ``deciders[k]`` on ``envs[k]``.
    Each step joins every cell's live observations in one batch (cell order) for
    ``perturb(x, rows)``, ``rows[k]`` the rows of cell ``k`` (0 once its episodes have all ended), so
    the attack's network passes run at the joined batch; each decider decides on its own rows. A cell's
    statistics are those of its own `run_episodes` where ``perturb`` treats rows independently
    (`runtime.attacks.joined`)."""
    obs = [env.reset()[0] for env in envs]
    n = [env.num_envs for env in envs]
    returns = [np.zeros(m, np.float64) for m in n]
    success = [np.zeros(m, bool) for m in n]
    actions = [np.zeros(m, np.int64) for m in n]
    failures: list[dict[str, np.ndarray]] = [{} for _ in envs]
    flips, decisions = [0] * len(envs), [0] * len(envs)
    counts = [np.zeros(0, np.int64) for _ in envs]
    while not all(env.done.all() for env in envs):
        lives = [np.flatnonzero(~env.done) for env in envs]  # finished episodes ignore their action
        running = [k for k, live in enumerate(lives) if len(live)]
        xs = {k: to_unit_float(obs[k][lives[k]], envs[k].single_observation_space, device) for k in running}
        seen = xs
        if perturb is not None:
            attacked = perturb(torch.cat([xs[k] for k in running]), [len(live) for live in lives])
            seen = dict(zip(running, attacked.split([len(lives[k]) for k in running])))
        for k in running:
            chosen = deciders[k].act(seen[k])
            if perturb is not None:
                flips[k] += int((chosen != deciders[k].act(xs[k])).sum())
            decisions[k] += len(lives[k])
            taken = chosen.cpu().numpy()
            actions[k][lives[k]] = taken
            tally = np.bincount(taken, minlength=len(counts[k]))
            tally[:len(counts[k])] += counts[k]
            counts[k] = tally
            obs[k], rewards, terminated, _, info = envs[k].step(actions[k])
            returns[k] += rewards
            success[k] |= success_of(info, terminated)
            for name, flags in (failures_of(info) if failures_of is not None else {}).items():
                failures[k][name] = failures[k].get(name, np.zeros(n[k], bool)) | flags
    return [EpisodeStats(returns=returns[k], success=success[k], flips=flips[k], decisions=decisions[k],
                         failures=failures[k], action_counts=counts[k]) for k in range(len(envs))]


class RandomDecider:
    """Uniformly random actions from its own generator: the floor of the normalised return."""

    def __init__(self, n_actions: int, seed: int):
        self.n_actions = n_actions
        self.generator = torch.Generator().manual_seed(seed)

    def act(self, obs: Tensor) -> Tensor:
        return torch.randint(self.n_actions, (obs.shape[0],), generator=self.generator).to(obs.device)
