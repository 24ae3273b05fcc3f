"""Atari games (the paper's appendix B) on ``ale_py.ALEInterface``, batched, with the event layer that
auxiliary tasks' rewards are computed from.

Why not ``ale_py``'s own vector env: it reports neither the RAM nor the score of each emulator frame,
and two events of the paper's tasks need them (Road Runner's eaten seed piles and River Raid's refuelling,
`runtime.envs.atari_events`); its ``reward_clipping`` is also on by default, which would destroy ``score``
and ``points(n)``. Here every env is its own ``ALEInterface`` stepped in this process (one emulator thread
per worker process: the study runs its jobs in parallel processes), with the standard preprocessing of
Mnih et al. (2015) as CleanRL's ``ppo_atari`` applies it:

* frame skip K (``frame_skip``, 4): an agent step repeats its action for K emulator frames; the
  observation is the pixel-wise max of the last two frames' grey screens (ALE's own luminance),
  resized to ``screen_size`` x ``screen_size`` (84) by area averaging (`area_resize`), rounded to uint8;
* a stack of the last ``frame_stack`` (4) such frames: observation ``(frame_stack, 84, 84)`` uint8 in
  [0, 255], scaled to [0, 1] once, at the network (`runtime.envs.to_unit_float`);
* at every game start, 1..``noop_max`` (30) NOOP frames drawn uniformly, then the fire reset: FIRE and
  action 2 as one agent step each (CleanRL's NoopResetEnv and FireResetEnv); the stack starts as copies
  of the first frame;
* after every lost life (the game not over) the fire reset again, inside the step that lost it: CleanRL's
  EpisodicLifeEnv makes each life an episode whose reset presses FIRE. Without it River Raid's next jet
  waits for FIRE or a move forever (measured: a player who NOOPs after launching the first jet was still on
  the second after 20,000 steps, 8 games of 8; with it all 8 games ended within 588 steps); Road Runner's
  pause after a lost life ends on its own, earlier with FIRE (an idle bird: 70-100 steps from one lost life
  to the next without, 6-36 with); Space Invaders does not wait. At the game start FIRE comes too early
  for River Raid, which ignores input for its first 80 frames: there the jet waits for the agent's first
  FIRE or move, as in CleanRL's wrappers;
* sticky actions (Machado et al., 2018) with ``repeat_action_probability`` (0.25, the ``-v5`` protocol
  the file's ``ALE/...-v5`` id names): at every frame the previous frame's action is played again with
  that probability. CleanRL trains on ``...NoFrameskip-v4`` (no sticky actions); we keep the ``-v5``
  setting the id promises, and it is part of every artifact's key. The draws are ours (the env's
  generator), not the emulator's: ALE's ``cloneState`` does not save the previous action, so with
  ALE's own sticky actions a restored game diverges from the original within a few steps (measured on
  Road Runner), and resuming a run could not be exact;
* an episode is a whole game (until game over, ``terminated``); it is truncated after
  ``max_episode_frames`` emulator frames (108,000: 30 minutes of play). A lost life is not the end of
  an episode: ``info["life_lost"]`` reports it, and PPO's "episodic life" cut (training only) reads it.
  Rewards are never clipped here (the learner clips where its recipe says so).

Events of a step (`StepEvents`; `kprlang.vocab` documents them for the checker): ``score`` (the game's
score change over the step's K frames, and the fire reset's after a lost life), ``points(n)`` (how many
of those frames scored exactly n: a 4-frame change of 90 = 30 + 60 in two frames pays both ``points(30)``
and ``points(60)``; a compound within one frame is lost, see the vocabulary's doc for its measured
frequency), ``life_lost`` (lives lost during the step) and the game's RAM events. A task's reward is the
compiled sum of its terms over them (`runtime.envs.rewards`).

Budget note: the paper's "10M frames" per policy are 2.5M agent steps at frame skip 4.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, partial
from typing import Any

import ale_py
import numpy as np
import torch
from ale_py import roms
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from kprlang.ir import Reward
from kprlang.vocab import RIVERRAID, ROADRUNNER, SPACEINVADERS, EnvVocab
from runtime.envs.base import EnvAdapter
from runtime.envs.atari_events import RAM_EVENTS, RamEvent
from runtime.envs.rewards import CompiledReward, EventValue, compile_reward

SCREEN = (210, 160)
"""The ALE screen, rows x columns."""
RAM_SIZE = 128
FIRE, NOOP = 1, 0
FIRE_RESET = (FIRE, 2)
"""The fire reset's actions, one agent step each (CleanRL's FireResetEnv)."""
DYNAMICS_VERSION = 2
"""Bumped whenever the games' stepping changes, so artifacts of the old env are not reused (part of the
adapter's `cache_key`). 1: FIRE at the game start only (River Raid's next jet waited after a lost life)."""

ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)  # no banner from every emulator


def area_weights(n_in: int, n_out: int) -> torch.Tensor:
    """``(n_out, n_in)`` float32: row i averages the input interval ``[i * s, (i + 1) * s)``, ``s = n_in /
    n_out``, each input cell weighted by how much of it lies inside (rows sum to 1): area resampling as
    OpenCV's ``INTER_AREA`` computes it, written as a matrix."""
    s = n_in / n_out
    edges = np.arange(n_out + 1) * s
    cells = np.arange(n_in)
    overlap = np.clip(np.minimum(edges[1:, None], cells[None, :] + 1) - np.maximum(edges[:-1, None], cells[None, :]), 0, None)
    return torch.from_numpy((overlap / s).astype(np.float32))


def area_resize(frames: np.ndarray, rows: torch.Tensor, cols: torch.Tensor) -> np.ndarray:
    """``(n, H, W)`` uint8 -> ``(n, h, w)`` uint8: ``rows`` ``(h, H)`` @ frame @ ``cols.T`` ``(W, w)``,
    rounded to the nearest integer (a convex combination of [0, 255] values stays in range). In torch,
    whose matrix products keep to the process's torch threads (numpy's BLAS spins threads of its own,
    measured 40x slower beside busy worker processes)."""
    out = rows @ torch.from_numpy(frames).to(torch.float32) @ cols.T
    return out.round_().to(torch.uint8).numpy()


def max_steps(max_episode_frames: int, frame_skip: int) -> int:
    """The agent steps after which a game of at most ``max_episode_frames`` frames is truncated."""
    return max(1, max_episode_frames // frame_skip)


@dataclass(frozen=True)
class StepEvents:
    """What the emulator reported during one agent step of ``n`` envs (K = frame skip): the inputs of
    every event. Rows of envs that did not play this step (evaluation: episode over) are zero."""

    rewards: np.ndarray
    """``(n, F)`` int64: ``ALEInterface.act``'s score change of each frame. F = K, or 3K on a step where a
    game lost a life and played the fire reset (its frames follow the step's; other rows are padded with
    frames that score nothing and repeat the last lives and RAM)."""
    lives: np.ndarray
    """``(n, F + 1)`` int64: lives before the step and after each frame."""
    ram: np.ndarray | None
    """``(n, F + 1, 128)`` uint8: the RAM before the step and after each frame; None when no event of
    the reward reads it."""

    @property
    def score(self) -> np.ndarray:
        """``(n,)`` float64: the step's score change."""
        return self.rewards.sum(axis=1).astype(np.float64)

    @property
    def life_lost(self) -> np.ndarray:
        """``(n,)`` float64: lives lost during the step (0 or 1 in practice)."""
        return np.clip(self.lives[:, :-1] - self.lives[:, 1:], 0, None).sum(axis=1).astype(np.float64)

    def points(self, n: int) -> np.ndarray:
        """``(n,)`` float64: frames of the step whose score change is exactly ``n``."""
        return (self.rewards == n).sum(axis=1).astype(np.float64)


@dataclass(frozen=True, eq=False)
class Game:
    """One game: its vocabulary, ROM and how each of its events is read from a `StepEvents`."""

    vocab: EnvVocab
    rom: str
    """``ale_py.roms`` name."""

    @cached_property
    def ram_events(self) -> dict[str, RamEvent]:
        return RAM_EVENTS.get(self.vocab.name, {})

    @cached_property
    def event_values(self) -> dict[str, EventValue]:
        """Event name -> ``value(step, **args)`` (`runtime.envs.rewards`)."""
        values: dict[str, EventValue] = {"score": _score, "points": _points, "life_lost": _life_lost}
        values.update({name: partial(_ram_event, read) for name, read in self.ram_events.items()})
        return values


def _score(step: StepEvents) -> np.ndarray:
    return step.score


def _points(step: StepEvents, n: int) -> np.ndarray:
    return step.points(int(n))


def _life_lost(step: StepEvents) -> np.ndarray:
    return step.life_lost


def _ram_event(read: RamEvent, step: StepEvents) -> np.ndarray:
    return read(step.ram, step.rewards, step.lives)


GAMES: dict[str, Game] = {g.vocab.name: g for g in (
    Game(ROADRUNNER, "road_runner"),
    Game(RIVERRAID, "riverraid"),
    Game(SPACEINVADERS, "space_invaders"),
)}


class AtariBatch(VectorEnv):
    """``num_envs`` games stepped together (a gymnasium `VectorEnv`, same-step autoreset), rewarded by a
    task's compiled reward.

    ``autoreset=True`` (training): a game that ends restarts at once; its returned observation is the new
    game's first and ``info["final_obs"]`` (n, ...) holds the last one of the game that ended (equal to
    the returned observation elsewhere). ``autoreset=False`` (evaluation): an ended game stays done (see
    `done`); later steps ignore its action, pay it 0 and do not run its emulator.

    ``info`` per step: ``"life_lost"`` (n,) bool; ``"score"`` (n,) float64, the game's score change
    (whatever the task's reward); ``"final_obs"`` with autoreset.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, game: Game, reward: Reward, num_envs: int, seed: int | np.random.Generator | None = None,
                 autoreset: bool = True, frame_skip: int = 4, frame_stack: int = 4, screen_size: int = 84,
                 repeat_action_probability: float = 0.25, max_episode_frames: int = 108_000, noop_max: int = 30) -> None:
        n = num_envs
        self.game, self.num_envs, self.autoreset = game, n, autoreset
        self.frame_skip, self.noop_max, self.sticky = frame_skip, noop_max, float(repeat_action_probability)
        self.max_steps = max_steps(max_episode_frames, frame_skip)
        """Agent steps after which a game is truncated."""
        self.reward: CompiledReward = compile_reward(reward, game.event_values)
        self._reads_ram = bool(self.reward.events & game.ram_events.keys())
        self.rng = np.random.default_rng(seed)
        self.ales: list[ale_py.ALEInterface] = []
        for _ in range(n):
            ale = ale_py.ALEInterface()
            ale.setInt("random_seed", int(self.rng.integers(2**31 - 1)))
            ale.setFloat("repeat_action_probability", 0.0)  # sticky actions are drawn here (module docstring)
            ale.loadROM(roms.get_rom_path(game.rom))
            self.ales.append(ale)
        self.actions = self.ales[0].getMinimalActionSet()
        meanings = tuple(a.name for a in self.actions)
        if meanings != game.vocab.action_meanings:
            raise RuntimeError(f"{game.rom}: ale-py's action set {meanings} differs from the vocabulary's "
                               f"{game.vocab.action_meanings}")
        self._fire = FIRE < len(meanings) and meanings[FIRE] == "FIRE"
        self._rows = area_weights(SCREEN[0], screen_size)
        self._cols = area_weights(SCREEN[1], screen_size)
        self.frames = np.zeros((n, frame_stack, screen_size, screen_size), np.uint8)
        """The stacked observation of every env, oldest frame first."""
        self.t = np.zeros(n, np.int64)
        self.done = np.zeros(n, bool)
        """With autoreset=False: which games have ended."""
        self.last_action = np.zeros(n, np.int64)
        """The action each emulator played on its last frame (what a sticky frame repeats)."""
        self._screens = np.zeros((n, 2, *SCREEN), np.uint8)
        self.single_observation_space = spaces.Box(0, 255, shape=self.frames.shape[1:], dtype=np.uint8)
        self.single_action_space = spaces.Discrete(len(self.actions))
        self.observation_space = spaces.Box(0, 255, shape=self.frames.shape, dtype=np.uint8)
        self.action_space = spaces.MultiDiscrete(np.full(n, len(self.actions)))

    # ---- one env ----------------------------------------------------------------------------------

    def _play(self, i: int, action: int, rewards: np.ndarray, lives: np.ndarray, ram: np.ndarray | None) -> bool:
        """Env ``i`` plays ``action`` for K frames (fewer if the game ends; each frame repeats the previous
        one's action with the sticky probability), writing each frame's score change into ``rewards``
        (K,), lives into ``lives`` (K + 1,) and RAM into ``ram`` (K + 1, 128), and the last two frames'
        screens into ``_screens[i]``; returns whether the game is over."""
        ale, k_last = self.ales[i], self.frame_skip - 1
        sticky = self.rng.random(self.frame_skip) < self.sticky if self.sticky > 0 else np.zeros(self.frame_skip, bool)
        lives[0] = ale.lives()
        if ram is not None:
            ale.getRAM(ram[0])
        over = False
        for k in range(self.frame_skip):
            if not sticky[k]:
                self.last_action[i] = action
            rewards[k] = ale.act(self.actions[self.last_action[i]])
            lives[k + 1] = ale.lives()
            if ram is not None:
                ale.getRAM(ram[k + 1])
            over = ale.game_over(with_truncation=False)
            if over or k == k_last:
                ale.getScreenGrayscale(self._screens[i, 1])
                if k < k_last or k_last == 0:  # one frame to pool: it is both
                    self._screens[i, 0] = self._screens[i, 1]
            elif k == k_last - 1:
                ale.getScreenGrayscale(self._screens[i, 0])
            if over:
                lives[k + 2:] = lives[k + 1]  # the frames the game did not play repeat its last state
                if ram is not None:
                    ram[k + 2:] = ram[k + 1]
                break
        return over

    def _fire_reset(self, idx: np.ndarray, rewards: np.ndarray, lives: np.ndarray, ram: np.ndarray | None,
                    terminated: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Envs ``idx``, which lost a life on this step, play the fire reset; returns the step's event
        arrays extended by its frames (padded for the other envs: see `StepEvents`) and sets
        ``terminated`` where the game ended during it."""
        k, m = self.frame_skip, len(FIRE_RESET) * self.frame_skip
        rewards = np.concatenate([rewards, np.zeros((self.num_envs, m), np.int64)], axis=1)
        lives = np.concatenate([lives, np.repeat(lives[:, -1:], m, axis=1)], axis=1)
        if ram is not None:
            ram = np.concatenate([ram, np.repeat(ram[:, -1:], m, axis=1)], axis=1)
        for i in idx:
            for j, action in enumerate(FIRE_RESET, start=1):
                s = j * k  # the block's first column: the state before its first frame
                block_ram = None if ram is None else ram[i, s:s + k + 1]
                if self._play(i, action, rewards[i, s:s + k], lives[i, s:s + k + 1], block_ram):
                    terminated[i] = True
                    lives[i, s + k + 1:] = lives[i, s + k]  # the frames the game did not play repeat its last state
                    if ram is not None:
                        ram[i, s + k + 1:] = ram[i, s + k]
                    break
        return rewards, lives, ram

    def _frame(self, idx: np.ndarray) -> np.ndarray:
        """``(len(idx), s, s)`` uint8: the max-pooled, resized frame of envs ``idx``."""
        return area_resize(self._screens[idx].max(axis=1), self._rows, self._cols)

    def _start(self, idx: np.ndarray) -> None:
        """New games at ``idx``: reset, random NOOP frames, the fire reset, a stack of the first frame."""
        k = self.frame_skip
        scratch_r, scratch_l = np.zeros(k, np.int64), np.zeros(k + 1, np.int64)
        for i in idx:
            ale = self.ales[i]
            ale.reset_game()
            self.last_action[i] = NOOP
            for _ in range(int(self.rng.integers(1, self.noop_max + 1))):
                ale.act(self.actions[NOOP])
                if ale.game_over(with_truncation=False):
                    ale.reset_game()
            for action in (FIRE_RESET if self._fire else (NOOP,)):
                if self._play(i, action, scratch_r, scratch_l, None):
                    ale.reset_game()
        self.frames[idx] = self._frame(idx)[:, None]
        self.t[idx] = 0
        self.done[idx] = False

    # ---- the VectorEnv API ------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start every game (noop starts drawn from a new generator when ``seed`` is given); returns
        obs (n, frame_stack, s, s) uint8 and an empty info."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._start(np.arange(self.num_envs))
        return self.frames.copy(), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Play ``actions`` (n,) ints in [0, |A|); returns obs, reward (n,) float32, terminated,
        truncated (n,) bool and info (see the class docstring)."""
        n, k = self.num_envs, self.frame_skip
        actions = np.asarray(actions)
        live = np.flatnonzero(~self.done)
        rewards, lives = np.zeros((n, k), np.int64), np.zeros((n, k + 1), np.int64)
        ram = np.zeros((n, k + 1, RAM_SIZE), np.uint8) if self._reads_ram else None
        terminated = np.zeros(n, bool)
        for i in live:
            terminated[i] = self._play(i, int(actions[i]), rewards[i], lives[i], None if ram is None else ram[i])
        lost = np.flatnonzero((StepEvents(rewards=rewards, lives=lives, ram=None).life_lost > 0) & ~terminated)
        if self._fire and len(lost):
            rewards, lives, ram = self._fire_reset(lost, rewards, lives, ram, terminated)
        self.frames[live, :-1] = self.frames[live, 1:]
        self.frames[live, -1] = self._frame(live)
        self.t[live] += 1
        events = StepEvents(rewards=rewards, lives=lives, ram=ram)
        reward = np.zeros(n, np.float32)
        reward[live] = self.reward(events)[live]
        truncated = np.zeros(n, bool)
        truncated[live] = ~terminated[live] & (self.t[live] >= self.max_steps)
        info: dict[str, Any] = {"life_lost": events.life_lost > 0, "score": events.score}
        ended = np.flatnonzero(terminated | truncated)
        if self.autoreset:
            info["final_obs"] = self.frames.copy()
            if len(ended):
                self._start(ended)
        else:
            self.done[ended] = True
        return self.frames.copy(), reward, terminated, truncated, info

    # ---- exact resume -----------------------------------------------------------------------------

    def get_state(self) -> dict[str, Any]:
        """Everything the next steps depend on, as plain data: each emulator's state with its RNG, the
        frame stacks, step counters, done flags, last actions and the generator's state."""
        return {"ale": [np.frombuffer(a.cloneState(include_rng=True).serialize(), np.uint8).copy() for a in self.ales],
                "frames": self.frames.copy(), "t": self.t.copy(), "done": self.done.copy(),
                "last_action": self.last_action.copy(), "rng": self.rng.bit_generator.state}

    def set_state(self, state: dict[str, Any]) -> None:
        for ale, blob in zip(self.ales, state["ale"], strict=True):
            ale.restoreState(ale_py.ALEState(np.asarray(blob, np.uint8).tobytes()))
        self.frames[:], self.t[:], self.done[:] = state["frames"], state["t"], state["done"]
        self.last_action[:] = state["last_action"]
        self.rng.bit_generator.state = state["rng"]


class AtariAdapter(EnvAdapter):
    """A game for the study (`GAMES`): settings of `kprlang.vocab`'s Atari entries; no episode
    "succeeds" (the report gives returns, not a success rate)."""

    state_encoder = "conv"
    entry_point = "ale_py.env:AtariEnv"
    budget_family = "atari"
    has_success = False

    @cached_property
    def game(self) -> Game:
        return GAMES[self.vocab.name]

    @property
    def observation_space(self) -> spaces.Box:
        s, c = int(self.params["screen_size"]), int(self.params["frame_stack"])
        return spaces.Box(0, 255, shape=(c, s, s), dtype=np.uint8)

    @property
    def max_episode_steps(self) -> int:
        return max_steps(int(self.params["max_episode_frames"]), int(self.params["frame_skip"]))

    def make(self, reward: Reward, num_envs: int, seed: int | np.random.Generator, autoreset: bool = True) -> AtariBatch:
        p = self.params
        return AtariBatch(self.game, reward, num_envs, seed, autoreset, frame_skip=int(p["frame_skip"]),
                          frame_stack=int(p["frame_stack"]), screen_size=int(p["screen_size"]),
                          repeat_action_probability=float(p["repeat_action_probability"]),
                          max_episode_frames=int(p["max_episode_frames"]), noop_max=int(p["noop_max"]))

    def success(self, info: dict[str, Any], terminated: np.ndarray) -> np.ndarray:
        return np.zeros_like(terminated, dtype=bool)

    def cache_key(self) -> dict[str, Any]:
        return {**super().cache_key(), "ale_py": ale_py.__version__, "dynamics": DYNAMICS_VERSION}


class RoadRunnerAdapter(AtariAdapter):
    vocab = ROADRUNNER


class RiverRaidAdapter(AtariAdapter):
    vocab = RIVERRAID


class SpaceInvadersAdapter(AtariAdapter):
    vocab = SPACEINVADERS


ATARI_ADAPTERS: tuple[type[AtariAdapter], ...] = (RoadRunnerAdapter, RiverRaidAdapter, SpaceInvadersAdapter)
