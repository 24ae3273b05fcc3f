"""`FoodCourtBatch`: the court as a batched env on gymnasium's `VectorEnv` API (same-step autoreset)."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from kprlang.ir import Reward
from runtime.envs.rewards import CompiledReward, compile_reward
from runtime.envs.foodcourt.court import ARRIVE, BACKWARD, COMPLETE, DIRS, EMPTY, EVENT_VALUES, FAIL, FO, FOOD, FOOD_CODE, FORWARD, FX, GO, GRID, HEADER_STALL_CELL, HEADER_TABLE_CELL, INVALID, MAIN_REWARD, MIN_CELL_PX, NONE, NOOP, N_ACTIONS, N_EVENTS, N_PLACES, N_POSES, OTHER_FOOD, OTHER_STALL, OTHER_TABLE, PICK, PICKUP, PICK_UP, PUT, PUTDOWN, PUT_DOWN, STALL, STALL_CELLS, StepEvents, TABLE, TABLE_CELLS, TR, TRAY, TRAY_RETURN, TURN_LEFT, TURN_RIGHT, USED_TRAY, task_goal
from runtime.envs.foodcourt.layout import Layout
from runtime.envs.foodcourt.render import art
from runtime.envs.foodcourt.expert import Planner


class FoodCourtBatch(VectorEnv):
    """``num_envs`` food-court episodes stepped together (module docstring), a gymnasium `VectorEnv` with
    the study's conventions (`runtime.envs.base`; `GoalGridBatch` spells them out): same-step autoreset
    with ``info["final_obs"]``, or with ``autoreset=False`` ended episodes that stay `done`.

    `step` returns ``info`` with ``"success"`` (n,) bool (terminated: the task done), ``"events"`` (the
    step's `StepEvents`) and, with autoreset, ``"final_obs"`` (n, 3, S, S).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    STATE_ARRAYS = ("pos", "heading", "hands", "tops", "eat_timer", "served", "stall", "table", "seen", "t",
                    "done")
    """The arrays that, with the generator, are the whole state of a running batch."""

    def __init__(self, num_envs: int, reward: Reward = MAIN_REWARD, seed: int | np.random.Generator | None = None,
                 autoreset: bool = True, *, image_size: int = 128, stalls: int = 3, tables: int = 4,
                 eat_steps: int = 10, max_steps: int = 1000) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, not {num_envs}")
        if not 1 <= stalls <= len(STALL_CELLS):
            raise ValueError(f"stalls={stalls}: the court has room for 1-{len(STALL_CELLS)} food stalls")
        if not 1 <= tables <= len(TABLE_CELLS):
            raise ValueError(f"tables={tables}: the court has room for 1-{len(TABLE_CELLS)} tables")
        if image_size < GRID * MIN_CELL_PX:
            raise ValueError(f"image_size={image_size} is too small for the layout: its {GRID}x{GRID} cells need "
                             f"{MIN_CELL_PX} px each, so image_size >= {GRID * MIN_CELL_PX}")
        if image_size % GRID:
            raise ValueError(f"image_size={image_size} must be a multiple of {GRID} (the court is {GRID}x{GRID} cells)")
        if eat_steps < 1:
            raise ValueError(f"eat_steps must be at least 1, not {eat_steps}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, not {max_steps}")
        n = num_envs
        self.num_envs, self.autoreset, self.eat_steps, self.max_steps = n, autoreset, eat_steps, max_steps
        self.image_size = image_size
        self.layout = Layout.of(stalls, tables)
        self._art = art(stalls, tables, image_size)
        self.reward = reward
        self.compiled: CompiledReward = compile_reward(reward, EVENT_VALUES)
        self.goal = task_goal(reward)
        """``(g, N_EVENTS)`` bool (`task_goal`)."""
        self._planner = Planner(stalls, tables, reward)
        self.rng = np.random.default_rng(seed)
        self.pos = np.zeros((n, 2), np.int64)
        """(row, col) of the robot."""
        self.heading = np.zeros(n, np.int64)
        self.hands = np.zeros(n, np.int64)
        """Item code held."""
        self.tops = np.zeros((n, self.layout.n_places), np.int64)
        """Item code on each place's top (the tray return's is always empty)."""
        self.eat_timer = np.zeros(n, np.int64)
        """Steps the customer at table y still eats (0: not eating)."""
        self.served = np.zeros(n, bool)
        self.stall = np.zeros(n, np.int64)
        """The instructed stall x, 0-based."""
        self.table = np.zeros(n, np.int64)
        """The instructed table y, 0-based."""
        self.seen = np.zeros((n, N_EVENTS), bool)
        """Which events have fired in the episode."""
        self.t = np.zeros(n, np.int64)
        self.done = np.zeros(n, bool)
        """With autoreset=False: which episodes have ended."""
        shape = (3, image_size, image_size)
        self.single_observation_space = spaces.Box(0, 255, shape=shape, dtype=np.uint8)
        self.single_action_space = spaces.Discrete(N_ACTIONS)
        self.observation_space = spaces.Box(0, 255, shape=(n, *shape), dtype=np.uint8)
        self.action_space = spaces.MultiDiscrete(np.full(n, N_ACTIONS))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start all ``num_envs`` episodes (from a new generator when ``seed`` is given); ``options`` may
        fix the instructed ``stall`` and ``table`` (1-based) of all of them. Returns obs (n, 3, S, S) and
        an empty info."""
        fixed: dict[str, int] = {}
        for key, value in (options or {}).items():
            count = {"stall": self.layout.stalls, "table": self.layout.tables}.get(key)
            if count is None:
                raise ValueError(f"unknown reset option {key!r}: the food court takes 'stall' and 'table'")
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= count:
                raise ValueError(f"instructed {key} {value} does not exist: this court has {key}s 1-{count}")
            fixed[key] = int(value) - 1
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._start(np.arange(self.num_envs), fixed.get("stall"), fixed.get("table"))
        return self._obs(), {}

    def _start(self, idx: np.ndarray, stall: int | None = None, table: int | None = None) -> None:
        """New episodes at ``idx``: the instructions (0-based; given ones replace the drawn ones, so the
        draws do not depend on them), then the robot's pose."""
        m = len(idx)
        self.stall[idx] = self.rng.integers(self.layout.stalls, size=m)
        self.table[idx] = self.rng.integers(self.layout.tables, size=m)
        pose = self.layout.start_poses[self.rng.integers(len(self.layout.start_poses), size=m)]
        if stall is not None:
            self.stall[idx] = stall
        if table is not None:
            self.table[idx] = table
        cell, self.heading[idx] = np.divmod(pose, 4)
        self.pos[idx] = np.stack(np.divmod(cell, GRID), axis=1)
        for name in ("hands", "tops", "eat_timer", "served", "seen", "t", "done"):
            getattr(self, name)[idx] = 0

    def _facing(self) -> np.ndarray:
        """``(n,)`` int64: the place each robot faces, -1 where none."""
        ahead = self.pos + DIRS[self.heading]
        return self.layout.place_of_cell[ahead[:, 0], ahead[:, 1]]

    def _category(self, place: np.ndarray) -> np.ndarray:
        """``(n,)`` int64: the event place of each env's ``place`` (`_event_place`)."""
        return _event_place(self.layout, place, self.stall, self.table)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Apply ``actions`` (n,) in {0..6}; returns obs (n, 3, S, S) uint8, reward (n,) float32,
        terminated (n,) bool, truncated (n,) bool, info (see the class docstring)."""
        a = np.asarray(actions, np.int64).reshape(self.num_envs)
        if ((a < 0) | (a >= N_ACTIONS)).any():
            raise ValueError(f"actions must lie in 0-{N_ACTIONS - 1}, got {a[(a < 0) | (a >= N_ACTIONS)][0]}")
        n, k = self.num_envs, self.layout.stalls
        idx = np.arange(n)
        live = ~self.done
        before = self._category(self._facing())
        was_eating = live & (self.eat_timer > 0)

        move = np.where(a == FORWARD, 1, np.where(a == BACKWARD, -1, 0)) * live
        target = self.pos + DIRS[self.heading] * move[:, None]
        moved = (move != 0) & self.layout.floor[target[:, 0], target[:, 1]]
        self.pos[moved] = target[moved]
        self.heading[:] = (self.heading + np.where(a == TURN_RIGHT, 1, np.where(a == TURN_LEFT, -1, 0)) * live) % 4

        face = self._facing()
        cat = self._category(face)
        fc = np.maximum(face, 0)
        top = np.where(face >= 0, self.tops[idx, fc], EMPTY)
        at_stall, at_table = (face >= 0) & (face < k), (face >= k) & (face < self.layout.tray_return)
        at_return = face == self.layout.tray_return
        eating_here = (self.eat_timer > 0) & (face == k + self.table)
        pick, put = live & (a == PICK_UP), live & (a == PUT_DOWN)
        pick_ok = pick & (self.hands == EMPTY) & (at_stall | (at_table & (top != EMPTY) & ~eating_here))
        put_ok = put & (self.hands != EMPTY) & (at_return | ((at_stall | at_table) & (top == EMPTY)))

        got = np.where(at_stall & (top == EMPTY), FOOD_CODE + fc, top)
        held = self.hands.copy()
        self.hands[pick_ok] = got[pick_ok]
        self.tops[idx[pick_ok], fc[pick_ok]] = EMPTY
        onto = put_ok & ~at_return
        self.tops[idx[onto], fc[onto]] = held[onto]
        self.hands[put_ok] = EMPTY
        serve = onto & (face == k + self.table) & (held == FOOD_CODE + self.stall) & ~self.served
        self.served |= serve
        self.eat_timer[was_eating] -= 1
        eaten = was_eating & (self.eat_timer == 0)
        self.tops[idx[eaten], k + self.table[eaten]] = USED_TRAY
        self.eat_timer[serve] = self.eat_steps

        flags = np.zeros((n, N_EVENTS), bool)
        arrived = live & (cat >= 0) & (cat != before)
        flags[idx[arrived], ARRIVE + cat[arrived]] = True
        item_got, item_held = _item_of(got, self.stall), _item_of(held, self.stall)
        flags[idx[pick_ok], PICKUP + item_got[pick_ok] * N_PLACES + cat[pick_ok]] = True
        flags[idx[put_ok], PUTDOWN + item_held[put_ok] * N_PLACES + cat[put_ok]] = True
        flags[:, COMPLETE] = put_ok & at_return & (held == USED_TRAY)
        flags[:, :INVALID] &= ~self.seen[:, :INVALID]  # first time only
        flags[:, INVALID] = (pick & ~pick_ok) | (put & ~put_ok)
        self.seen |= flags
        report = StepEvents(flags)

        self.t[live] += 1
        reward = np.where(live, self.compiled(report), 0.0).astype(np.float32)
        terminated = live & self._task_done()
        truncated = live & ~terminated & (self.t >= self.max_steps)
        info: dict[str, Any] = {"success": terminated.copy(), "events": report}
        ended = terminated | truncated
        obs = self._obs()
        if self.autoreset:
            info["final_obs"] = obs.copy()
            if ended.any():
                restart = np.flatnonzero(ended)
                self._start(restart)
                obs[restart] = self._obs(restart)
        else:
            self.done |= ended
        return obs, reward, terminated, truncated, info

    def _task_done(self) -> np.ndarray:
        """``(n,)`` bool: every goal row of `goal` has a fired event (`task_goal`)."""
        if not len(self.goal):
            return np.zeros(self.num_envs, bool)
        return (self.seen[:, None, :] & self.goal[None]).any(axis=2).all(axis=1)

    def _obs(self, idx: np.ndarray | None = None) -> np.ndarray:
        """``(len(idx), 3, S, S)`` uint8 of the envs ``idx`` (all by default): the background with every
        stall, table, the header digits and the robot painted over it (`runtime.envs.foodcourt.render.Art`). The places and digits
        sit at the same cells in every env: they are written by slicing, only the robot by fancy indexing."""
        art, lay = self._art, self.layout
        sel = slice(None) if idx is None else idx
        tops, table = self.tops[sel], self.table[sel]
        n, c, km = len(tops), art.c, lay.stalls + lay.tables
        places = np.arange(km)
        eating = (self.eat_timer[sel] > 0)[:, None] & (places[None] == (lay.stalls + table)[:, None])
        fixed = np.concatenate([(places * art.codes + tops[:, :km]) * 2 + eating,
                                art.digits + np.stack([self.stall[sel], table], axis=1)], axis=1)
        cells = [*map(tuple, lay.place_cells[:km]), HEADER_STALL_CELL, HEADER_TABLE_CELL]
        obs = np.empty((n, 3, self.image_size, self.image_size), np.uint8)
        obs[:] = art.background
        for j, (r, col) in enumerate(cells):
            obs[:, :, r * c:(r + 1) * c, col * c:(col + 1) * c] = art.bank[fixed[:, j]]
        pos = self.pos[sel]
        robot = art.robot + self.heading[sel] * art.codes + self.hands[sel]
        obs.reshape(n, 3, GRID, c, GRID, c)[np.arange(n), :, pos[:, 0], :, pos[:, 1], :] = art.bank[robot]
        return obs

    def get_state(self) -> dict[str, Any]:
        """Everything `step` depends on, as plain data: copies of `STATE_ARRAYS` and the generator's
        ``bit_generator.state``; `set_state` restores it exactly."""
        return {"rng": self.rng.bit_generator.state, **{name: getattr(self, name).copy() for name in self.STATE_ARRAYS}}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a `get_state` of a batch with the same settings; a ValueError if an array's shape or
        dtype differs."""
        for name in self.STATE_ARRAYS:
            mine, theirs = getattr(self, name), np.asarray(state[name])
            if mine.shape != theirs.shape or mine.dtype != theirs.dtype:
                raise ValueError(f"foodcourt state {name!r} is {theirs.dtype}{list(theirs.shape)}, this batch has "
                                 f"{mine.dtype}{list(mine.shape)}")
            mine[...] = theirs
        self.rng = np.random.Generator(type(self.rng.bit_generator)())
        self.rng.bit_generator.state = state["rng"]

    # ----------------------------------------------------------------------------------------------
    # The expert

    def expert_actions(self) -> np.ndarray:
        """``(n,)`` int64: the scripted expert's action for each env (module docstring; NOOP for a done
        episode or a task it finds no plan for). A function of the state alone."""
        lay, k = self.layout, self.layout.stalls
        out = np.full(self.num_envs, NOOP, np.int64)
        pose = (self.pos[:, 0] * GRID + self.pos[:, 1]) * 4 + self.heading
        face = lay.facing[pose]
        kinds = _kinds(self.tops, self.stall)
        worlds = self._worlds(kinds)
        for i in np.flatnonzero(~self.done):
            macros = self._planner.first_macros(worlds[i])
            if not macros:
                continue
            dist, first = lay.nav(self._blocked(i))
            best: tuple[int, tuple[int, int, int], int] | None = None
            for macro in macros:
                for p in self._targets(i, macro, kinds[i]):
                    key = (0 if p < 0 else int(dist[p, pose[i]]), macro, p)
                    if best is None or key < best:
                        best = key
            assert best is not None, "an abstract plan names a place the court lacks"
            d, (op, _, _), p = best
            if op == FAIL:
                out[i] = PUT_DOWN if self.hands[i] == EMPTY else PICK_UP
            elif d >= N_POSES:  # only blocked paths lead there: take an unrestricted one
                out[i] = lay.nav()[1][p, pose[i]]
            elif d > 0:
                out[i] = first[p, pose[i]]
            elif op == GO:  # facing it already, yet it never arrived (a hand-set pose): turn away and back
                out[i] = TURN_LEFT
            elif op == PICK and face[i] == k + self.table[i] and self.eat_timer[i] > 0:
                out[i] = NOOP  # wait for the customer to finish
            else:
                out[i] = PICK_UP if op == PICK else PUT_DOWN
        return out

    def _worlds(self, kinds: np.ndarray) -> list[tuple[Any, ...]]:
        """Each env's abstract world for `Planner` (from item kinds ``(n, P)`` of `_kinds`)."""
        n, k, m = self.num_envs, self.layout.stalls, self.layout.tables
        idx = np.arange(n)
        hands = _kinds(self.hands[:, None], self.stall)[:, 0]
        sx = kinds[idx, self.stall]
        tx = np.where(self.eat_timer > 0, TR, kinds[idx, k + self.table])
        onehot = kinds[:, :, None] == np.arange(1, 4)  # (n, P, 3): FX, FO, TR
        other_stall = (np.arange(k)[None] != self.stall[:, None])
        other_table = (np.arange(m)[None] != self.table[:, None])
        os_ = (onehot[:, :k] & other_stall[:, :, None]).sum(axis=1)
        ot = (onehot[:, k:k + m] & other_table[:, :, None]).sum(axis=1)
        fired = (self.seen & self._planner.relevant) @ (1 << np.arange(N_EVENTS, dtype=np.int64))
        return [(h, s, t, tuple(o1), tuple(o2), bool(v), f) for h, s, t, o1, o2, v, f in
                zip(hands.tolist(), sx.tolist(), tx.tolist(), os_.tolist(), ot.tolist(), self.served.tolist(),
                    fired.tolist())]

    def _blocked(self, i: int) -> frozenset[int]:
        """The places env i must not face on its way: those whose unfired ``arrive`` has a negative weight."""
        cats = [c for c in self._planner.avoid_arrive if not self.seen[i, ARRIVE + c]]
        if not cats:
            return frozenset()
        places = np.arange(self.layout.n_places)
        cat_of = _event_place(self.layout, places, self.stall[i], self.table[i])
        return frozenset(int(p) for p in places[np.isin(cat_of, cats)])

    def _targets(self, i: int, macro: tuple[int, int, int], kinds: np.ndarray) -> list[int]:
        """The concrete places (ids) where env i can carry out ``macro``; [-1] for FAIL (acts in place)."""
        op, cat, what = macro
        k, m = self.layout.stalls, self.layout.tables
        if op == FAIL:
            return [-1]
        if cat == STALL:
            return [int(self.stall[i])]
        if cat == TABLE:
            return [k + int(self.table[i])]
        if cat == TRAY_RETURN:
            return [k + m]
        places = [s for s in range(k) if s != self.stall[i]] if cat == OTHER_STALL else \
            [k + j for j in range(m) if j != self.table[i]]
        if op == GO:
            return places
        want = NONE if op == PUT else what  # a PUT needs an empty top
        return [p for p in places if kinds[p] == want]


def _event_place(layout: Layout, place: np.ndarray, stall: np.ndarray | int, table: np.ndarray | int) -> np.ndarray:
    """The event place (`STALL` ... `OTHER_TABLE`, -1 where ``place`` is -1) of place ids ``place`` for
    the instructed ``stall`` and ``table`` (0-based; broadcast against ``place``)."""
    k = layout.stalls
    cat = np.where(place < k, np.where(place == stall, STALL, OTHER_STALL),
                   np.where(place == k + table, TABLE, OTHER_TABLE))
    cat = np.where(place == layout.tray_return, TRAY_RETURN, cat)
    return np.where(place < 0, -1, cat)


def _item_of(code: np.ndarray, stall: np.ndarray) -> np.ndarray:
    """The vocabulary item (`FOOD`: made at the instructed stall, `OTHER_FOOD`, `TRAY`) of item codes
    ``(n,)`` held or placed, for each env's instructed ``stall`` ``(n,)`` (0-based)."""
    return np.where(code == USED_TRAY, TRAY, np.where(code - FOOD_CODE == stall, FOOD, OTHER_FOOD))


def _kinds(codes: np.ndarray, stall: np.ndarray) -> np.ndarray:
    """Item codes ``(n, ...)`` as the planner's kinds (`NONE`, `FX`, `FO`, `TR`) for each env's stall x."""
    x = stall.reshape(-1, *([1] * (codes.ndim - 1)))
    return np.where(codes == EMPTY, NONE, np.where(codes == USED_TRAY, TR, np.where(codes - FOOD_CODE == x, FX, FO)))
