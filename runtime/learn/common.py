"""What the learners share: the types of their arguments, and the resume file that lets a killed run go
on and end exactly as an uninterrupted one would.

A learner names the *parts* of its run that carry state between steps (networks, optimizers, random
generators, the env, an adversary) and its loop's own variables; `ResumeFile.save` writes all of them
at once, atomically, and `ResumeFile.restore` puts them back. The file is read with
``torch.load(weights_only=True)`` (never unpickling code): a part's state is plain data, tensors and
numpy arrays.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Callable, Protocol, Union

import numpy as np
import torch
from gymnasium.vector import VectorEnv
from torch import Tensor, nn

from kprlang.files import write_atomic
from runtime.errors import ResumeFileError

MakeEnv = Callable[[int, np.random.Generator], VectorEnv]
"""``make_env(num_envs, rng)``: the training envs of one task (same-step autoreset)."""

Log = Callable[[int, dict[str, float]], None]
"""``log(global_step, {metric name: value})``."""


class Adversary(Protocol):
    """Perturbs training states (`runtime.learn.adversarial.UnionAdversary`)."""

    clean_weight: float

    def __call__(self, model: nn.Module, obs: Tensor) -> Tensor: ...


class Stateful(Protocol):
    """A part whose state is plain data (an env batch, an adversary, a demonstration sampler)."""

    def get_state(self) -> Any: ...

    def set_state(self, state: Any) -> None: ...


Part = Union[nn.Module, torch.optim.Optimizer, np.random.Generator, torch.Generator, Stateful, None]
"""What `ResumeFile` saves and restores: a network or optimizer (its state dict), a numpy or torch
generator (its state), anything with ``get_state``/``set_state``; None, or an object without
``get_state``, has no state to keep."""

RESUME_FORMAT = 3
"""Bumped whenever what a resume file holds changes; a file of another format is refused."""


def _part_state(part: Part) -> Any:
    if isinstance(part, (nn.Module, torch.optim.Optimizer)):
        return part.state_dict()
    if isinstance(part, np.random.Generator):
        return part.bit_generator.state
    if isinstance(part, torch.Generator):
        return part.get_state()
    get_state = getattr(part, "get_state", None)
    return get_state() if callable(get_state) else None


def _set_part_state(part: Part, state: Any) -> None:
    if isinstance(part, (nn.Module, torch.optim.Optimizer)):
        part.load_state_dict(state)
    elif isinstance(part, np.random.Generator):
        part.bit_generator.state = state
    elif isinstance(part, torch.Generator):
        part.set_state(state)
    elif state is not None:
        part.set_state(state)  # type: ignore[union-attr]


def has_state(part: Part) -> bool:
    """Whether `ResumeFile` keeps ``part``'s state (an env without ``get_state`` restarts from a reset)."""
    return _part_state(part) is not None


def encode(value: Any) -> Any:
    """Plain data with numpy arrays -> what ``torch.load(weights_only=True)`` reads: each array as a
    tensor sharing its memory (no copy of a replay buffer's frames), marked to come back as an array."""
    if isinstance(value, np.ndarray):
        return {"__ndarray__": torch.from_numpy(np.ascontiguousarray(value))}
    if isinstance(value, dict):
        return {k: encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(encode(v) for v in value)
    return value


def decode(value: Any) -> Any:
    """The inverse of `encode`."""
    if isinstance(value, dict) and "__ndarray__" in value:
        return value["__ndarray__"].numpy()
    if isinstance(value, dict):
        return {k: decode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(decode(v) for v in value)
    return value


@dataclasses.dataclass(frozen=True)
class ResumeFile:
    """A learner's resume file at ``path``, for the run of ``config`` (a dataclass) by ``learner``.

    Layout: ``{"format", "learner", "config", "parts": {name: state}, "loop": {...}}``, where ``loop``
    is the learner's own variables between steps (its step index, episode accumulators, logged rows).
    """

    path: Path
    learner: str
    config: Any

    @classmethod
    def at(cls, path: str | os.PathLike | None, learner: str, config: Any) -> ResumeFile | None:
        return None if path is None else cls(Path(path), learner, config)

    def save(self, parts: dict[str, Part], loop: dict[str, Any]) -> None:
        """Write every part's state and ``loop`` atomically (a kill mid-write leaves the previous file)."""
        payload = {"format": RESUME_FORMAT, "learner": self.learner, "config": dataclasses.asdict(self.config),
                   "parts": {name: encode(_part_state(part)) for name, part in parts.items()}, "loop": encode(loop)}
        write_atomic(self.path, lambda f: torch.save(payload, f))  # streamed: a replay buffer is not copied

    def restore(self, parts: dict[str, Part]) -> dict[str, Any] | None:
        """Put the saved state back into ``parts`` and return the saved ``loop``; None when there is no
        file. A `ResumeFileError` naming the file when it was written by another format, learner or config."""
        if not self.path.exists():
            return None
        state = torch.load(self.path, weights_only=True, map_location="cpu")
        if state.get("format") != RESUME_FORMAT or state.get("learner") != self.learner:
            raise ResumeFileError(f"resume file {self.path} is a {state.get('learner', 'ppo')} file of format "
                                  f"{state.get('format')}; this version reads {self.learner} files of format "
                                  f"{RESUME_FORMAT}: delete it to train from the start")
        if state["config"] != dataclasses.asdict(self.config):
            raise ResumeFileError(f"resume file {self.path} was written for another {self.learner.upper()} config: "
                                  f"{state['config']!r}")
        saved = state["parts"]
        for name, part in parts.items():
            if (saved.get(name) is None) != (not has_state(part)):
                have = "has" if has_state(part) else "has no"
                raise ResumeFileError(f"resume file {self.path} was written by a run whose {name} differs: this run "
                                      f"{have} {name} state to restore; delete the file to train from the start")
            _set_part_state(part, decode(saved[name]))
        return decode(state["loop"])


def replay(log: Log | None, rows: list[list]) -> None:
    """Hand ``log`` the rows a run logged before its resume file was written, so its curve is whole."""
    if log is not None:
        for global_step, metrics in rows:
            log(global_step, metrics)
