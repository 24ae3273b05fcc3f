"""CartPole (gymnasium's ``CartPole-v1`` dynamics) reporting the events `cartpole.kpr` declares, through the
``info["events"]`` convention of `runtime.envs.user`: a list of ``{"name": ..., "args": {...}}`` dicts, one
per event that happened on the step.

Events: ``step_alive`` (the pole has not fallen: every step the episode goes on), ``pole_upright`` (within
``upright_degrees`` of vertical), ``cart_in(zone)`` (``center``: within ``center_width`` of the middle;
``left``/``right`` otherwise), and ``pole_fell`` (the step the episode terminates).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
from gymnasium.envs.classic_control.cartpole import CartPoleEnv


class EventCartPole(gymnasium.Wrapper):
    """``CartPoleEnv`` with its events in ``info["events"]`` (its own +1 reward is left as it is: the
    study computes each task's reward from the events)."""

    def __init__(self, upright_degrees: float = 6.0, center_width: float = 0.5) -> None:
        super().__init__(CartPoleEnv())
        self.upright = math.radians(upright_degrees)
        self.center_width = center_width

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "events": []}

    def step(self, action: int):
        obs, reward, terminated, truncated, info = self.env.step(action)
        x, _, theta, _ = (float(v) for v in obs)
        events: list[dict[str, Any]] = []
        if terminated:
            events.append({"name": "pole_fell"})
        else:
            events.append({"name": "step_alive"})
            if abs(theta) < self.upright:
                events.append({"name": "pole_upright"})
        zone = "center" if abs(x) < self.center_width else ("left" if x < 0 else "right")
        events.append({"name": "cart_in", "args": {"zone": zone}})
        return obs, reward, terminated, truncated, {**info, "events": events}
