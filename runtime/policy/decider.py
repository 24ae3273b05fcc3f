"""What acts: a method as the evaluation plays it, and as a learned adversary's victim deploys it."""

from __future__ import annotations

from typing import Protocol

from torch import Tensor


class Decider(Protocol):
    """A policy's greedy decision: ``act(obs)``, ``(B, *obs)`` unit-float observations ->
    ``(B,)`` int64 actions."""

    def act(self, obs: Tensor) -> Tensor: ...
