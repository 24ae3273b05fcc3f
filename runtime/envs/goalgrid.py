"""The goal-finding gridworld of the paper's appendix A, batched in numpy, plus a gymnasium wrapper.

A ``size`` x ``size`` grid holds the agent and a few objects. Each object has a color, a shape and a
letter (``kprlang.vocab.GOALGRID_COLORS/SHAPES/LETTERS``, 4 values each). The agent moves UP (row-1),
DOWN (row+1), LEFT (col-1) or RIGHT (col+1); a move into the wall leaves it in place. Stepping onto an
object fires ``reach(color=c, shape=s, letter=l)`` with that object's attributes and terminates the
episode; after ``max_steps`` steps the episode is truncated.

Observation: uint8 ``(C, size, size)`` with ``C = 1 + 4 + 4 + 4 = 13`` planes in {0, 1}: plane 0 is
the agent, planes 1-4 the colors, 5-8 the shapes, 9-12 the letters (in vocabulary order). An object sets
its color, shape and letter plane at its cell.

Reward (a ``kprlang.ir.Reward``), per step::

    r_t = sum_{event terms i} coef_i * [the reached object matches every argument term i names]
          + sum_{constant terms} coef

The paper's main task is ``10*reach(orange, star, T) - 10*reach(blue, diamond, O) - 1``.

Layouts (`Layout.for_reward`): one object per event term, carrying the attributes that term names and
random values for the ones it leaves out; a reward with fewer than two event terms is padded with
distractor objects up to two objects. Every random choice is uniform over the attribute triples allowed
for that object: an object made for term i must not match any other term j, and a distractor must match
no term at all. Where that is impossible (e.g. term j names a subset of term i's attributes) the
constraint is dropped: the object made for term i then only has to match term i. So a main-task episode
always holds the orange star T and the blue diamond O, and an auxiliary task such as
``10*reach(color=orange) - 1`` is trained on an orange object of random shape and letter plus a
non-orange distractor: the main task's episodes lie inside its training distribution.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from kprlang.ir import Event, Reward, RewardTerm
from kprlang.vocab import GOALGRID, GOALGRID_COLORS, GOALGRID_LETTERS, GOALGRID_SHAPES
from runtime.envs.base import EnvAdapter

ATTRIBUTES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("color", GOALGRID_COLORS),
    ("shape", GOALGRID_SHAPES),
    ("letter", GOALGRID_LETTERS),
)
N_VALUES = 4
"""Values per attribute (every attribute has 4)."""
N_PLANES = 1 + len(ATTRIBUTES) * N_VALUES
MIN_OBJECTS = 2
"""Layouts with fewer event terms than this are padded with distractors."""

# (row, col) displacement of each action, in GOALGRID.action_meanings order: UP, DOWN, LEFT, RIGHT.
MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)

# Every attribute triple (color index, shape index, letter index), shape (64, 3).
TRIPLES = np.array(list(itertools.product(range(N_VALUES), repeat=len(ATTRIBUTES))), dtype=np.int64)

MAIN_REWARD = Reward(
    terms=(
        RewardTerm(coef=10.0, event=Event(name="reach", args={"color": "orange", "shape": "star", "letter": "T"})),
        RewardTerm(coef=-10.0, event=Event(name="reach", args={"color": "blue", "shape": "diamond", "letter": "O"})),
        RewardTerm(coef=-1.0),
    )
)
"""The paper's main task: find the orange star T, avoid the blue diamond O, -1 per step."""


def event_matches(event: Event, triples: np.ndarray) -> np.ndarray:
    """Whether objects with attribute ``triples`` (..., 3) (indices; -1: no object) fire ``event``.

    Returns a bool array of shape ``triples.shape[:-1]``. A value outside the vocabulary never matches.
    """
    if event.name != "reach":
        raise ValueError(f"goalgrid emits only reach(...) events, not {event.name}(...)")
    names = {name: (k, values) for k, (name, values) in enumerate(ATTRIBUTES)}
    match = triples[..., 0] >= 0
    for arg, value in event.args.items():
        if arg not in names:
            raise ValueError(f"reach(...) has no argument {arg!r}; it takes {', '.join(names)}")
        k, values = names[arg]
        value_index = values.index(value) if value in values else -2  # -2: matches no object
        match &= triples[..., k] == value_index
    return match


def triple_to_args(triple: np.ndarray) -> dict[str, str]:
    """Attribute indices (3,) -> ``{"color": ..., "shape": ..., "letter": ...}``."""
    return {name: values[int(i)] for (name, values), i in zip(ATTRIBUTES, triple)}


@dataclass(frozen=True)
class Layout:
    """Which attribute triples each object slot of an episode may take.

    ``candidates[k]`` holds the indices into `TRIPLES` allowed for object k (sampled uniformly);
    ``values[t]`` is the event part of the reward for reaching an object with triple t, shape (64,).
    """

    candidates: tuple[np.ndarray, ...]
    values: np.ndarray

    @classmethod
    def for_reward(cls, reward: Reward) -> Layout:
        """The layout rule of the module docstring."""
        terms = reward.event_terms
        match = np.zeros((len(terms), len(TRIPLES)), bool)  # match[i, t]: triple t fires term i
        for i, term in enumerate(terms):
            match[i] = event_matches(term.event, TRIPLES)
        values = np.array([t.coef for t in terms]) @ match.astype(np.float64)
        candidates = []
        for i in range(len(terms)):
            others = np.delete(match, i, axis=0).any(axis=0)
            for allowed in (match[i] & ~others, match[i], ~others, np.ones(len(TRIPLES), bool)):
                if allowed.any():
                    break
            candidates.append(np.flatnonzero(allowed))
        distractor = ~match.any(axis=0)
        for _ in range(len(terms), MIN_OBJECTS):
            candidates.append(np.flatnonzero(distractor if distractor.any() else np.ones(len(TRIPLES), bool)))
        return cls(candidates=tuple(candidates), values=values.astype(np.float32))

    @property
    def n_objects(self) -> int:
        return len(self.candidates)


class GoalGridBatch(VectorEnv):
    """``num_envs`` independent goal-grid episodes stepped together, a gymnasium `VectorEnv`.

    ``autoreset=True`` (training): gymnasium's same-step autoreset, an episode that ends restarts at
    once; the observation returned for it is the new episode's first, and ``info["final_obs"]`` holds
    the last observation of the one that ended. ``autoreset=False`` (evaluation): an ended episode
    stays done; later steps ignore its action, pay it 0 reward and report it neither terminated nor
    truncated again (see `done`).

    `step` returns ``info`` with, per index:

    * ``"reached"``: (n, 3) int64, the attribute indices (color, shape, letter) of the object reached on
      this step, -1 where none was;
    * ``"event_reward"``: (n,) float32, the event part of this step's reward (0 where none fired); an
      episode is a success when it ends with ``event_reward > 0`` (main task: the orange star T);
    * ``"final_obs"``: (n, C, size, size), only with autoreset (equal to the returned obs where no
      episode ended).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        reward: Reward = MAIN_REWARD,
        size: int = 7,
        max_steps: int = 30,
        seed: int | np.random.Generator | None = None,
        autoreset: bool = True,
    ) -> None:
        n = num_envs
        self.num_envs, self.size, self.max_steps, self.autoreset = n, size, max_steps, autoreset
        self.reward = reward
        self.layout = Layout.for_reward(reward)
        if size * size < 1 + self.layout.n_objects:
            raise ValueError(f"a {size}x{size} grid cannot hold the agent and {self.layout.n_objects} objects")
        self.rng = np.random.default_rng(seed)
        k = self.layout.n_objects
        self.agent = np.zeros((n, 2), np.int64)  # (row, col)
        self.object_pos = np.zeros((n, k, 2), np.int64)
        self.object_triple = np.zeros((n, k), np.int64)  # index into TRIPLES
        self.object_planes = np.zeros((n, N_PLANES - 1, size, size), np.uint8)
        self.t = np.zeros(n, np.int64)
        self.done = np.zeros(n, bool)
        """With autoreset=False: which episodes have ended."""
        self.single_observation_space = spaces.Box(0, 1, shape=(N_PLANES, size, size), dtype=np.uint8)
        self.single_action_space = spaces.Discrete(len(MOVES))
        self.observation_space = spaces.Box(0, 1, shape=(n, N_PLANES, size, size), dtype=np.uint8)
        self.action_space = spaces.MultiDiscrete(np.full(n, len(MOVES)))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start all ``num_envs`` episodes (from a new generator when ``seed`` is given); returns obs
        (n, C, size, size) and an empty info."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._start(np.arange(self.num_envs))
        return self._obs(), {}

    def _start(self, idx: np.ndarray) -> None:
        """Lay out new episodes at indices ``idx``: agent and objects on distinct random cells."""
        m, k, s = len(idx), self.layout.n_objects, self.size
        cells = self.rng.random((m, s * s)).argsort(axis=1)[:, : 1 + k]  # distinct cells per episode
        rows, cols = np.divmod(cells, s)
        self.agent[idx] = np.stack([rows[:, 0], cols[:, 0]], axis=1)
        self.object_pos[idx] = np.stack([rows[:, 1:], cols[:, 1:]], axis=2)
        for j, cand in enumerate(self.layout.candidates):
            self.object_triple[idx, j] = cand[self.rng.integers(len(cand), size=m)]
        self.object_planes[idx] = 0
        ep = np.repeat(idx, k)
        r, c = self.object_pos[idx].reshape(-1, 2).T
        for a, plane_of_value in enumerate(TRIPLES[self.object_triple[idx]].reshape(-1, 3).T):
            self.object_planes[ep, a * N_VALUES + plane_of_value, r, c] = 1
        self.t[idx] = 0
        self.done[idx] = False

    def _obs(self) -> np.ndarray:
        agent_plane = np.zeros((self.num_envs, 1, self.size, self.size), np.uint8)
        agent_plane[np.arange(self.num_envs), 0, self.agent[:, 0], self.agent[:, 1]] = 1
        return np.concatenate([agent_plane, self.object_planes], axis=1)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Apply ``actions`` (n,) in {0..3}; returns obs (n, C, s, s) uint8, reward (n,) float32,
        terminated (n,) bool, truncated (n,) bool, info (see the class docstring)."""
        live = ~self.done
        moved = np.clip(self.agent + MOVES[np.asarray(actions)], 0, self.size - 1)
        self.agent[live] = moved[live]
        self.t[live] += 1

        hit = (self.object_pos == self.agent[:, None, :]).all(axis=2) & live[:, None]  # (n, k)
        reached_any = hit.any(axis=1)
        reached_triple = np.where(reached_any, self.object_triple[np.arange(self.num_envs), hit.argmax(axis=1)], -1)
        reached = np.where(reached_any[:, None], TRIPLES[reached_triple], -1)
        event_reward = np.where(reached_any, self.layout.values[reached_triple], 0.0).astype(np.float32)
        reward = np.where(live, event_reward + self.reward.constant, 0.0).astype(np.float32)
        terminated = reached_any
        truncated = live & ~terminated & (self.t >= self.max_steps)
        info: dict[str, Any] = {"reached": reached, "event_reward": event_reward}

        ended = terminated | truncated
        if self.autoreset:
            info["final_obs"] = self._obs()
            if ended.any():
                self._start(np.flatnonzero(ended))
        else:
            self.done |= ended
        return self._obs(), reward, terminated, truncated, info

    STATE_ARRAYS = ("agent", "object_pos", "object_triple", "object_planes", "t", "done")
    """The arrays that, with the generator, are the whole state of a running batch."""

    def get_state(self) -> dict[str, Any]:
        """Everything `step` depends on, as plain data: copies of `STATE_ARRAYS` and the generator's
        ``bit_generator.state`` (a dict of str and int); `set_state` restores it exactly, so a run
        resumed from it takes the same steps."""
        return {"rng": self.rng.bit_generator.state, **{name: getattr(self, name).copy() for name in self.STATE_ARRAYS}}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a `get_state` of a batch with the same settings; a ValueError if an array's shape
        or dtype differs."""
        for name in self.STATE_ARRAYS:
            mine, theirs = getattr(self, name), np.asarray(state[name])
            if mine.shape != theirs.shape or mine.dtype != theirs.dtype:
                raise ValueError(f"goalgrid state {name!r} is {theirs.dtype}{list(theirs.shape)}, this batch has "
                                 f"{mine.dtype}{list(mine.shape)}")
            mine[...] = theirs
        self.rng = np.random.Generator(type(self.rng.bit_generator)())
        self.rng.bit_generator.state = state["rng"]


class GoalGridEnv(gymnasium.Env):
    """One goal-grid episode as a gymnasium env (``kpr/GoalGrid-v0``), on the dynamics of `GoalGridBatch`.

    ``info["events"]`` lists the events fired on the step, as ``{"name": "reach", "args": {...}}``
    with all three attributes of the reached object.
    """

    metadata = {"render_modes": []}

    def __init__(self, size: int = 7, max_steps: int = 30, reward: Reward = MAIN_REWARD) -> None:
        self._batch = GoalGridBatch(1, reward=reward, size=size, max_steps=max_steps, autoreset=False)
        self.observation_space = self._batch.single_observation_space
        self.action_space = self._batch.single_action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._batch.rng = self.np_random
        return self._batch.reset()[0][0], {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self._batch.step(np.array([action]))
        reached = info["reached"][0]
        events = [{"name": "reach", "args": triple_to_args(reached)}] if reached[0] >= 0 else []
        return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), {"events": events}


class GoalGridAdapter(EnvAdapter):
    """The gridworld for the study: settings ``size`` and ``max_steps`` (`kprlang.vocab.GOALGRID`); an
    episode succeeds when it ends on an object whose event pays a positive reward."""

    vocab = GOALGRID
    state_encoder = "mlp"
    entry_point = "runtime.envs.goalgrid:GoalGridEnv"

    @property
    def observation_space(self) -> spaces.Box:
        s = self.params["size"]
        return spaces.Box(0, 1, shape=(N_PLANES, s, s), dtype=np.uint8)

    @property
    def max_episode_steps(self) -> int:
        return int(self.params["max_steps"])

    def make(self, reward: Reward, num_envs: int, seed: int | np.random.Generator, autoreset: bool = True) -> GoalGridBatch:
        return GoalGridBatch(num_envs, reward, size=self.params["size"], max_steps=self.params["max_steps"], seed=seed,
                             autoreset=autoreset)

    def success(self, info: dict[str, Any], terminated: np.ndarray) -> np.ndarray:
        return terminated & (info["event_reward"] > 0)
