"""What the study needs to know of an environment, in one protocol (`EnvAdapter`), and the one place
where stored observations become the networks' float inputs (`to_unit_float`).

An adapter is keyed by the name of its vocabulary (`kprlang.registry.ENVIRONMENTS`) and built from the
env's checked settings. It makes batched envs that follow gymnasium's `VectorEnv` API with same-step
autoreset (``info["final_obs"]`` holds the last observation of an episode that just ended), for any
task reward compiled from the vocabulary's events.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import VectorEnv

from kprlang.ir import Reward
from kprlang.vocab import EnvVocab


def to_unit_float(obs: np.ndarray, space: spaces.Box, device: str | torch.device = "cpu") -> torch.Tensor:
    """A batch of stored observations ``(B, *shape)`` as float32 in [0, 1] on ``device``: integer
    observations (uint8 frames, {0, 1} planes) are divided by the space's upper bound, exactly once,
    here at the network boundary; float observations pass as they are."""
    return unit_float(torch.from_numpy(np.ascontiguousarray(obs)).to(device), storage_high(space))


def storage_high(space: spaces.Box) -> float | None:
    """What stored integer observations of ``space`` are divided by (None: float observations)."""
    return float(np.max(space.high)) if np.issubdtype(space.dtype, np.integer) else None


def unit_float(x: torch.Tensor, high: float | None) -> torch.Tensor:
    """Stored observations already in torch -> float32 in [0, 1], as `to_unit_float` computes them."""
    if high is None:
        return x.to(torch.float32)
    x = x.to(torch.float32)
    return x if high == 1.0 else x / high


class EnvAdapter(ABC):
    """One environment as the study uses it (see the module docstring)."""

    vocab: ClassVar[EnvVocab]
    state_encoder: ClassVar[Literal["mlp", "conv"]]
    """Which state VAE suits its observations (`runtime.fusion.vae`)."""
    entry_point: ClassVar[str]
    """The single-episode gymnasium env registered under the vocabulary's gym id (``module:Class``)."""
    budget_family: ClassVar[str] = "gridworld"
    """Which presets of `runtime.study.budgets.FAMILIES` size its studies."""
    has_success: ClassVar[bool] = True
    """Whether an episode can end in success (`success`); the report gives no success rate otherwise."""

    def __init__(self, params: dict[str, Any]) -> None:
        self.params = dict(params)

    @property
    def gym_id(self) -> str:
        return self.vocab.gym_id

    @property
    def failure_modes(self) -> tuple[str, ...]:
        """The names of the vocabulary's failure modes (`kprlang.vocab.EnvVocab.failure_modes`), which
        `failures` flags."""
        return tuple(name for name, _ in self.vocab.failure_modes)

    @property
    def n_actions(self) -> int:
        return self.vocab.n_actions

    @property
    def default_learner(self) -> str:
        return self.vocab.default_learner

    @property
    @abstractmethod
    def observation_space(self) -> spaces.Box:
        """One observation's space: shape, dtype (what replay buffers store) and range."""

    @property
    @abstractmethod
    def max_episode_steps(self) -> int:
        """The episode cap (agent steps)."""

    @abstractmethod
    def make(self, reward: Reward, num_envs: int, seed: int | np.random.Generator, autoreset: bool = True) -> VectorEnv:
        """``num_envs`` episodes of ``reward`` stepped together; ``autoreset=False`` (evaluation) keeps
        ended episodes done, their actions ignored, and exposes which in ``env.done``."""

    @abstractmethod
    def success(self, info: dict[str, Any], terminated: np.ndarray) -> np.ndarray:
        """``(n,)`` bool: the episodes that ended on this step by achieving the task."""

    def from_native(self, obs: np.ndarray) -> np.ndarray:
        """Observations (one, or a batch) as the env itself emits them -> as the study stores them
        (`observation_space`). The built-in envs emit what the study stores."""
        return obs

    def failures(self, info: dict[str, Any]) -> dict[str, np.ndarray]:
        """Per `failure_modes` name, ``(n,)`` bool: the envs in which it happened on this step."""
        return {}

    def notes(self) -> list[str]:
        """What the run log should say about the env before the study starts (none for a built-in env)."""
        return []

    def cache_key(self) -> dict[str, Any]:
        """Everything about the env that changes a result: part of every artifact key."""
        return {"env": self.vocab.name, "gym_id": self.gym_id, "params": self.params}
