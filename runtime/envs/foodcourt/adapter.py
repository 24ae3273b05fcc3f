"""One episode as a gymnasium env (`FoodCourtEnv`) and the study's `FoodCourtAdapter`."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from kprlang.ir import Reward
from kprlang.vocab import FOODCOURT
from runtime.envs.base import EnvAdapter
from runtime.envs.foodcourt.court import DYNAMICS_VERSION, EVENTS, FOOD, MAIN_REWARD, OTHER_FOOD, OTHER_TABLE, StepEvents
from runtime.envs.foodcourt.batch import FoodCourtBatch


class FoodCourtEnv(gymnasium.Env):
    """One food-court episode as a gymnasium env (``kpr/FoodCourt-v0``), on the dynamics of
    `FoodCourtBatch`; ``render_mode="rgb_array"`` renders the observation as (S, S, 3).

    ``info``: ``"events"``, the events fired on the step as ``{"name": ..., "args": {...}}``, and
    ``"success"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, reward: Reward = MAIN_REWARD, render_mode: str | None = None, *, image_size: int = 128,
                 stalls: int = 3, tables: int = 4, eat_steps: int = 10, max_steps: int = 1000) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not supported; use 'rgb_array' or None")
        self.render_mode = render_mode
        self._batch = FoodCourtBatch(1, reward, autoreset=False, image_size=image_size, stalls=stalls,
                                     tables=tables, eat_steps=eat_steps, max_steps=max_steps)
        self.observation_space = self._batch.single_observation_space
        self.action_space = self._batch.single_action_space
        self._last = np.zeros(self.observation_space.shape, np.uint8)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._batch.rng = self.np_random
        self._last = self._batch.reset(options=options)[0][0]
        return self._last, {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self._batch.step(np.array([action]))
        self._last = obs[0]
        events = [{"name": name, "args": dict(args)} for (name, args), on in zip(EVENTS, info["events"].flags[0]) if on]
        return self._last, float(reward[0]), bool(terminated[0]), bool(truncated[0]), \
            {"events": events, "success": bool(info["success"][0])}

    def render(self) -> np.ndarray | None:
        """The current observation as ``(S, S, 3)`` uint8 with ``render_mode="rgb_array"``, else None."""
        return self._last.transpose(1, 2, 0).copy() if self.render_mode == "rgb_array" else None


class FoodCourtAdapter(EnvAdapter):
    """The food court for the study: settings ``max_steps``, ``image_size``, ``stalls``, ``tables`` and
    ``eat_steps`` (`kprlang.vocab.FOODCOURT`, its defaults where a setting is not given); an episode
    succeeds when it ends with the task done."""

    vocab = FOODCOURT
    state_encoder = "conv"
    entry_point = "runtime.envs.foodcourt:FoodCourtEnv"
    budget_family = "foodcourt"
    has_success = True

    def cache_key(self) -> dict[str, Any]:
        return {**super().cache_key(), "dynamics": DYNAMICS_VERSION}

    def _settings(self) -> dict[str, int]:
        return {p.name: int(self.params.get(p.name, p.default)) for p in self.vocab.params}

    @property
    def observation_space(self) -> spaces.Box:
        s = self._settings()["image_size"]
        return spaces.Box(0, 255, shape=(3, s, s), dtype=np.uint8)

    @property
    def max_episode_steps(self) -> int:
        return self._settings()["max_steps"]

    def make(self, reward: Reward, num_envs: int, seed: int | np.random.Generator, autoreset: bool = True) -> FoodCourtBatch:
        return FoodCourtBatch(num_envs, reward, seed, autoreset, **self._settings())

    def success(self, info: dict[str, Any], terminated: np.ndarray) -> np.ndarray:
        return terminated & np.asarray(info["success"], bool)

    def failures(self, info: dict[str, Any]) -> dict[str, np.ndarray]:
        """``wrong_table``: ``pickup`` or ``putdown`` of ``food`` or ``other_food`` at ``other_table`` fired on
        the step."""
        ev: StepEvents = info["events"]
        foods = [FOOD, OTHER_FOOD]
        return {"wrong_table": (ev.pickup[:, foods, OTHER_TABLE] | ev.putdown[:, foods, OTHER_TABLE]).any(axis=1)}
