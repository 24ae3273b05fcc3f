"""The Robot Food Court of the paper (section 4.2, appendix C; a Unity scene there) re-created on a grid
in numpy: batched episodes (`FoodCourtBatch`), a scripted expert for any task of its vocabulary, one
episode as a gymnasium env (`FoodCourtEnv`, ``kpr/FoodCourt-v0``) and the study's adapter.

Court: ``GRID`` x ``GRID`` = 8 x 8 cells of ``image_size / 8`` pixels, (row, col) from the top left::

        0  1  2  3  4  5  6  7
    0   H  H  H  H  H  H  H  H      header: the instructed stall and table numbers
    1   #  S1 #  S2 #  S3 #  #      food stalls 1-3 in the top wall
    2   #  .  .  .  .  .  .  S4     food stall 4 in the right wall
    3   #  .  T1 .  T2 .  T5 #
    4   R  .  .  .  .  .  .  #      R: the tray return, in the left wall
    5   #  .  T3 .  T4 .  T6 #
    6   #  .  .  .  .  .  .  #
    7   #  #  #  #  #  #  #  #

Stall i and table j always sit at the cells above (`STALL_CELLS`, `TABLE_CELLS`): a court of ``stalls``
stalls and ``tables`` tables (defaults 3 and 4) has S1..S``stalls`` and T1..T``tables``; the other stall
cells are wall, the other table cells floor. A customer sits at every table. Each episode draws the
instructed stall x and table y (uniformly, or fixed by ``reset(options={"stall": x, "table": y})``,
1-based) and the robot's start: a floor cell and heading (N, E, S, W) that faces no stall, table or tray
return (so every ``arrive`` needs a move), uniformly among those poses.

Actions (`kprlang.vocab.FOODCOURT` order): FORWARD / BACKWARD move one cell along / against the heading
when that cell is floor (else the robot stays); TURN_LEFT / TURN_RIGHT turn 90 degrees; PICK_UP /
PUT_DOWN act on the place the robot faces; NOOP.

Items: food (it remembers the stall that made it) and the used tray. The hands hold one item or none;
every stall top and table top holds one item or none. PICK_UP with empty hands takes the item on the
faced stall or table top; a stall with an empty top gives fresh food of its own. PUT_DOWN puts the held
item on the faced stall or table if its top is empty, or into the tray return (food there is discarded,
the tray returned). Food of stall x put on table y makes its customer eat (once an episode): for the
next ``eat_steps`` steps the food cannot be taken; at the end of the last of them it becomes the used
tray, on table y. Any other PICK_UP or PUT_DOWN (empty or full hands, facing the floor, a wall, an empty
table, an occupied top, the tray return for a pick-up, the customer eating) is ``invalid`` and changes
nothing. Stages (the paper): 1 food from stall x picked up, 2 delivered to table y, 3 eaten and the
used tray picked up from table y, 4 the tray put in the tray return, which is ``complete``.

Events of a step (`StepEvents`, one flag each; `kprlang.vocab` documents them for the checker), with
places ``stall`` / ``table`` (the instructed stall x / table y), ``other_stall`` / ``other_table`` (any
other) and ``tray_return``, and items ``food`` (made at the instructed stall x), ``other_food`` (made at
any other stall) and ``tray``: ``arrive(place)``: the robot now faces such a place and did not face one
before the step; ``pickup(item, place)``, ``putdown(item, place)``: the item carried and where it was
taken or left (so stage 2, ``putdown(food, table)``, is exactly the serving of table y: food of another
stall on table y is ``putdown(other_food, table)``, and food of another stall left on stall x and taken
again is ``pickup(other_food, stall)``); ``complete``; ``invalid``. Every
event but ``invalid`` fires only the first time in an episode for its arguments (one of each
``(item, place)``), so no reward can be farmed by picking up and putting down again; ``invalid`` fires
every time. An event term that leaves an argument out matches every value of it.

Reward: the task's `kprlang.ir.Reward` compiled over those events (`runtime.envs.rewards`), its constant
paid every live step. The main task `MAIN_REWARD` pays +10 per stage, +20 for ``complete``, -5 per
invalid action and -0.1 per step.

Termination: when the task is done (`task_goal`): a reward with a positive ``complete`` term is done when
``complete`` fires; any other when every event term with a positive coefficient has fired at least once
in the episode (T1 ``10*arrive(stall) - 0.1`` ends on arriving at stall x). A reward with no positive
event term is never done. Truncation after ``max_steps`` steps. ``info["success"]``: terminated.

Observation: uint8 ``(3, S, S)`` RGB, channels first, ``S = image_size``: a static background (walls,
floor, tray return, the header's stall and table icons) with the dynamic cells painted over it from a
sprite bank built once per layout and size (`_Art`): every stall (its colour, awning and number; the
item on its top), every table (number, customer, red shirt waiting, green eating; the item on it), the
robot (blue body, a yellow bar on its heading side, the held item in its middle), and in the header
the instructed stall and table numbers (white 3x5 digits, `GLYPHS`, scaled). Food is drawn in the
colour of the stall that made it, the used tray near white.

Expert (`FoodCourtBatch.expert_actions`): a planner for the batch's own reward (`_Planner`): breadth-
first search over abstract worlds (what the hands hold, the items on stall x, table y, the other stalls
and tables, whether the customer was served, which relevant events have fired) with macro steps "face
place P, then PICK_UP / PUT_DOWN" (or only face it, for ``arrive``), for the fewest macros that fire an
event of every goal term without firing a negative-coefficient event (if none exists, without that
restriction); among the first macros of such plans the nearest place wins. Navigation: breadth-first
search over (cell, heading) (`Layout.nav`) avoiding the poses that would fire a negative ``arrive``.
While the customer eats, the expert navigates to table y and waits (NOOP) facing it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from kprlang.ir import Event, Reward, RewardTerm
from kprlang.vocab import FOODCOURT, FOODCOURT_ITEMS, FOODCOURT_PLACES
from runtime.envs.base import EnvAdapter
from runtime.envs.rewards import CompiledReward, EventValue, compile_reward

GRID = 8
"""Cells per side of the image (row 0 is the header)."""
MIN_CELL_PX = 8
"""The smallest cell that holds a 3x5 digit and an item beside it."""
STALL_CELLS = ((1, 1), (1, 3), (1, 5), (2, 7))
TABLE_CELLS = ((3, 2), (3, 4), (5, 2), (5, 4), (3, 6), (5, 6))
TRAY_RETURN_CELL = (4, 0)
HEADER_STALL_CELL, HEADER_TABLE_CELL = (0, 1), (0, 5)
"""Where the header shows the instructed stall and table numbers (icons at their left)."""

FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT, PICK_UP, PUT_DOWN, NOOP = range(7)
N_ACTIONS = 7
DIRS = np.array([[-1, 0], [0, 1], [1, 0], [0, -1]], dtype=np.int64)
"""(row, col) step of each heading: N, E, S, W (TURN_RIGHT adds 1)."""
N_POSES = GRID * GRID * 4
"""Pose id of (row, col, heading): ``(row * GRID + col) * 4 + heading``."""

STALL, TABLE, TRAY_RETURN, OTHER_STALL, OTHER_TABLE = range(5)
FOOD, OTHER_FOOD, TRAY = range(3)
N_ITEMS = 3
assert FOODCOURT_PLACES == ("stall", "table", "tray_return", "other_stall", "other_table")
assert FOODCOURT_ITEMS == ("food", "other_food", "tray")
assert FOODCOURT.action_meanings == ("FORWARD", "BACKWARD", "TURN_LEFT", "TURN_RIGHT", "PICK_UP", "PUT_DOWN", "NOOP")

EMPTY, USED_TRAY = 0, 1
"""Item codes of hands and tops: nothing, the used tray, and ``FOOD_CODE + s`` for food of stall s
(0-based)."""
FOOD_CODE = 2

NONE, FX, FO, TR = range(4)
"""The expert's abstract item kinds: nothing, food of stall x, food of another stall, the used tray."""
EVENT_ITEM = {FX: FOOD, FO: OTHER_FOOD, TR: TRAY}
"""The vocabulary item of each abstract kind an event can carry."""
GO, PICK, PUT, FAIL = range(4)
"""Macro operations: face a place; face it and PICK_UP; face it and PUT_DOWN; an invalid action."""
DYNAMICS_VERSION = 2
"""Bumped whenever the court's dynamics, events or rewards change, so artifacts of the old court are not
reused (part of the adapter's `cache_key`). 1: ``food`` was food of any stall, so food of a stall not
instructed, put on table y, paid stage 2 without serving the customer (and, paying once, the real
delivery then paid nothing). 2: ``food`` is food of stall x, ``other_food`` the rest."""
MAX_MACROS = 12
"""The longest abstract plan searched for (the tasks of knowledge/foodcourt.kpr need at most 4)."""

N_PLACES = len(FOODCOURT_PLACES)
ARRIVE, PICKUP, PUTDOWN = 0, N_PLACES, N_PLACES * (1 + N_ITEMS)
COMPLETE, INVALID = N_PLACES * (1 + 2 * N_ITEMS), N_PLACES * (1 + 2 * N_ITEMS) + 1
N_EVENTS = N_PLACES * (1 + 2 * N_ITEMS) + 2
"""Concrete events, one flag column each: ``arrive(place)`` at ``ARRIVE + place``, ``pickup(item,
place)`` at ``PICKUP + item * N_PLACES + place``, ``putdown`` likewise from ``PUTDOWN``, then ``complete``
and ``invalid`` (place and item in vocabulary order)."""
EVENTS: tuple[tuple[str, dict[str, str]], ...] = (
    *(("arrive", {"place": p}) for p in FOODCOURT_PLACES),
    *(("pickup", {"item": i, "place": p}) for i in FOODCOURT_ITEMS for p in FOODCOURT_PLACES),
    *(("putdown", {"item": i, "place": p}) for i in FOODCOURT_ITEMS for p in FOODCOURT_PLACES),
    ("complete", {}), ("invalid", {}),
)
"""The name and arguments of each concrete event column."""

MAIN_REWARD = Reward(terms=(
    RewardTerm(coef=10.0, event=Event(name="pickup", args={"item": "food", "place": "stall"})),
    RewardTerm(coef=10.0, event=Event(name="putdown", args={"item": "food", "place": "table"})),
    RewardTerm(coef=10.0, event=Event(name="pickup", args={"item": "tray", "place": "table"})),
    RewardTerm(coef=10.0, event=Event(name="putdown", args={"item": "tray", "place": "tray_return"})),
    RewardTerm(coef=20.0, event=Event(name="complete", args={})),
    RewardTerm(coef=-5.0, event=Event(name="invalid", args={})),
    RewardTerm(coef=-0.1),
))
"""The main task TM of ``knowledge/foodcourt.kpr``."""


@dataclass(frozen=True)
class StepEvents:
    """The events of one step of ``n`` envs (module docstring); rows of envs that did not play are 0."""

    flags: np.ndarray
    """``(n, N_EVENTS)`` bool, columns as `EVENTS`."""

    @property
    def arrive(self) -> np.ndarray:
        """``(n, 5)`` bool by place."""
        return self.flags[:, ARRIVE:ARRIVE + N_PLACES]

    @property
    def pickup(self) -> np.ndarray:
        """``(n, N_ITEMS, N_PLACES)`` bool by item and place."""
        return self.flags[:, PICKUP:PUTDOWN].reshape(-1, N_ITEMS, N_PLACES)

    @property
    def putdown(self) -> np.ndarray:
        """``(n, N_ITEMS, N_PLACES)`` bool by item and place."""
        return self.flags[:, PUTDOWN:COMPLETE].reshape(-1, N_ITEMS, N_PLACES)

    @property
    def complete(self) -> np.ndarray:
        """``(n,)`` bool."""
        return self.flags[:, COMPLETE]

    @property
    def invalid(self) -> np.ndarray:
        """``(n,)`` bool."""
        return self.flags[:, INVALID]


def _select(flags: np.ndarray, *picks: tuple[str | None, tuple[str, ...]]) -> np.ndarray:
    """``(n,)`` float64: whether any flag of ``flags`` ``(n, *axes)`` matching ``picks`` (one ``(value,
    values)`` per axis; None matches every value, a value outside ``values`` none) is set."""
    index: list[Any] = [slice(None)]
    for value, values in picks:
        if value is None:
            index.append(slice(None))
        elif value in values:
            index.append(values.index(value))
        else:
            return np.zeros(len(flags), np.float64)
    return flags[tuple(index)].reshape(len(flags), -1).any(axis=1).astype(np.float64)


def _arrive(ev: StepEvents, place: str | None = None) -> np.ndarray:
    return _select(ev.arrive, (place, FOODCOURT_PLACES))


def _pickup(ev: StepEvents, item: str | None = None, place: str | None = None) -> np.ndarray:
    return _select(ev.pickup, (item, FOODCOURT_ITEMS), (place, FOODCOURT_PLACES))


def _putdown(ev: StepEvents, item: str | None = None, place: str | None = None) -> np.ndarray:
    return _select(ev.putdown, (item, FOODCOURT_ITEMS), (place, FOODCOURT_PLACES))


def _complete(ev: StepEvents) -> np.ndarray:
    return ev.complete.astype(np.float64)


def _invalid(ev: StepEvents) -> np.ndarray:
    return ev.invalid.astype(np.float64)


EVENT_VALUES: dict[str, EventValue] = {"arrive": _arrive, "pickup": _pickup, "putdown": _putdown,
                                        "complete": _complete, "invalid": _invalid}
"""Event name -> ``value(StepEvents, **args) -> (n,)`` (`runtime.envs.rewards`)."""

_BASIS = StepEvents(np.eye(N_EVENTS, dtype=bool))
"""One row per concrete event: a term's value on it says which concrete events the term matches."""


def term_masks(reward: Reward) -> list[tuple[float, str, np.ndarray]]:
    """Each event term of ``reward`` as ``(coef, event name, (N_EVENTS,) bool: the concrete events it
    matches)``; a ValueError for an event this env does not report."""
    compiled = compile_reward(reward, EVENT_VALUES)  # checks every event name
    return [(coef, term.event.name, value(_BASIS, **args) > 0)
            for (coef, value, args), term in zip(compiled.terms, reward.event_terms)]


def task_goal(reward: Reward) -> np.ndarray:
    """``(g, N_EVENTS)`` bool: the task is done once, for every row, one of its events has fired. The rows
    are the positive ``complete`` terms if there are any, else every positive event term (module
    docstring); ``g = 0`` (never done) without positive event terms."""
    positive = [(name, mask) for coef, name, mask in term_masks(reward) if coef > 0]
    if any(name == "complete" for name, _ in positive):
        positive = [(name, mask) for name, mask in positive if name == "complete"]
    return np.array([mask for _, mask in positive], bool).reshape(-1, N_EVENTS)


# --------------------------------------------------------------------------------------------------
# Layout and navigation


@dataclass(frozen=True, eq=False)
class Layout:
    """The fixed court of ``stalls`` stalls and ``tables`` tables (module docstring). Places are numbered
    stalls ``0..k-1``, tables ``k..k+m-1``, the tray return ``k+m``."""

    stalls: int
    tables: int
    place_cells: np.ndarray
    """``(P, 2)`` int64: the cell of each place."""
    place_of_cell: np.ndarray
    """``(GRID, GRID)`` int64: the place at a cell, -1 where none is."""
    floor: np.ndarray
    """``(GRID, GRID)`` bool: free floor."""
    start_poses: np.ndarray
    """``(Q,)`` int64: the pose ids a robot may start in (floor, facing no place)."""
    facing: np.ndarray
    """``(N_POSES,)`` int64: the place a pose faces, -1 where none (and for non-floor poses)."""
    _nav: dict[frozenset[int], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)

    @property
    def n_places(self) -> int:
        return self.stalls + self.tables + 1

    @property
    def tray_return(self) -> int:
        return self.stalls + self.tables

    @staticmethod
    @cache
    def of(stalls: int, tables: int) -> Layout:
        """The court of these counts (cached: one per counts)."""
        cells = [*STALL_CELLS[:stalls], *TABLE_CELLS[:tables], TRAY_RETURN_CELL]
        place_of_cell = np.full((GRID, GRID), -1, np.int64)
        for p, (r, c) in enumerate(cells):
            place_of_cell[r, c] = p
        floor = np.zeros((GRID, GRID), bool)
        floor[2:7, 1:7] = True
        floor[place_of_cell >= 0] = False
        facing = np.full(N_POSES, -1, np.int64)
        for r, c in zip(*np.nonzero(floor)):
            for h in range(4):
                facing[(r * GRID + c) * 4 + h] = place_of_cell[r + DIRS[h, 0], c + DIRS[h, 1]]
        on_floor = np.repeat(floor.reshape(-1), 4)
        start = np.flatnonzero(on_floor & (facing < 0))
        return Layout(stalls, tables, np.array(cells, np.int64), place_of_cell, floor, start, facing)

    def _next_pose(self, pose: int, action: int) -> int:
        """The pose after a motion action (FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT)."""
        cell, h = divmod(pose, 4)
        r, c = divmod(cell, GRID)
        if action in (TURN_LEFT, TURN_RIGHT):
            return cell * 4 + (h + (1 if action == TURN_RIGHT else -1)) % 4
        sign = 1 if action == FORWARD else -1
        nr, nc = r + sign * int(DIRS[h, 0]), c + sign * int(DIRS[h, 1])
        return (nr * GRID + nc) * 4 + h if self.floor[nr, nc] else pose

    def nav(self, blocked: frozenset[int] = frozenset()) -> tuple[np.ndarray, np.ndarray]:
        """Shortest paths to face each place, as ``(dist, first)``, both ``(P, N_POSES)`` int64: the
        fewest motion actions from a pose until the robot faces place p (``N_POSES`` where it cannot) and
        the first of them (-1 where it already faces p). Paths never pass through a pose facing a place
        in ``blocked`` (the start pose may face one). Breadth-first, actions tried in index order, the
        first facing pose in id order wins ties: deterministic. Cached per ``blocked``."""
        if blocked not in self._nav:
            floor_poses = np.flatnonzero(np.repeat(self.floor.reshape(-1), 4))
            allowed = ~np.isin(self.facing, list(blocked))
            dist = np.full((N_POSES, N_POSES), N_POSES, np.int64)  # dist[source, pose]
            first = np.full((N_POSES, N_POSES), -1, np.int64)
            succ = {int(u): [self._next_pose(int(u), a) for a in (FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT)]
                    for u in floor_poses}
            for s in floor_poses:
                dist[s, s] = 0
                queue = deque([int(s)])
                while queue:
                    u = queue.popleft()
                    for a, v in enumerate(succ[u]):
                        if allowed[v] and dist[s, v] == N_POSES:
                            dist[s, v] = dist[s, u] + 1
                            first[s, v] = a if u == s else first[s, u]
                            queue.append(v)
            to_dist = np.full((self.n_places, N_POSES), N_POSES, np.int64)
            to_first = np.full((self.n_places, N_POSES), -1, np.int64)
            for p in range(self.n_places):
                goals = np.flatnonzero(self.facing == p)
                best = dist[:, goals].argmin(axis=1)
                to_dist[p] = dist[np.arange(N_POSES), goals[best]]
                to_first[p] = first[np.arange(N_POSES), goals[best]]
            self._nav[blocked] = (to_dist, to_first)
        return self._nav[blocked]


# --------------------------------------------------------------------------------------------------
# Pictures

GLYPHS: dict[int, tuple[str, ...]] = {
    1: (".#.", "##.", ".#.", ".#.", "###"),
    2: ("##.", "..#", ".#.", "#..", "###"),
    3: ("##.", "..#", ".#.", "..#", "##."),
    4: ("#.#", "#.#", "###", "..#", "..#"),
    5: ("###", "#..", "##.", "..#", "##."),
    6: (".##", "#..", "###", "#.#", "###"),
}
"""3x5 digits 1-6 (the most stalls or tables a court has)."""

FLOOR_RGB, WALL_RGB, HEADER_RGB = (205, 200, 190), (70, 70, 80), (15, 15, 15)
STALL_RGB = ((200, 40, 40), (40, 90, 220), (30, 150, 60), (150, 50, 190))
FOOD_RGB = ((255, 150, 40), (60, 220, 255), (180, 255, 60), (255, 100, 220))
"""Food is drawn in the colour of the stall that made it (index: stall)."""
TRAY_RGB, TABLE_RGB, COUNTER_RGB = (235, 235, 235), (130, 85, 45), (225, 220, 210)
SKIN_RGB, WAITING_RGB, EATING_RGB = (240, 200, 160), (210, 30, 30), (20, 200, 20)
RETURN_RGB, SLOT_RGB = (150, 150, 165), (25, 25, 25)
ROBOT_RGB, HEADING_RGB = (30, 50, 150), (255, 230, 0)


class _Art:
    """The static background ``(3, S, S)`` and the sprite bank ``(B, 3, c, c)`` of one layout and size.

    Bank ids: stall or table p (0-based place) with top item ``code`` and eating flag ``e`` at
    ``(p * (k + 2) + code) * 2 + e``; the robot with heading h holding ``code`` at ``robot + h * (k + 2)
    + code``; header digit d (1-based) at ``digits + d - 1``.
    """

    def __init__(self, layout: Layout, image_size: int) -> None:
        k, m = layout.stalls, layout.tables
        self.c = c = image_size // GRID
        self.codes = k + 2
        bg = np.empty((3, GRID, c, GRID, c), np.uint8)  # (channel, row, y, col, x)
        for r in range(GRID):
            for col in range(GRID):
                bg[:, r, :, col, :] = self._cell_background(layout, r, col)
        sprites = []
        for p in range(k + m):
            r, col = layout.place_cells[p]
            for code in range(self.codes):
                for eating in (False, True):
                    s = self._cell_background(layout, r, col)
                    if p >= k:
                        self._customer(s, eating)
                    self._item(s, code, self._px(8), self._px(15))
                    sprites.append(s)
        self.robot = len(sprites)
        for h in range(4):
            for code in range(self.codes):
                sprites.append(self._robot(h, code))
        self.digits = len(sprites)
        for d in GLYPHS:
            s = self._fill(HEADER_RGB)
            sc = self._digit_scale()
            self._digit(s, d, (c - 5 * sc) // 2, (c - 3 * sc) // 2, (255, 255, 255))
            sprites.append(s)
        self.bank = np.stack(sprites)
        self.background = bg.reshape(3, image_size, image_size)

    def _px(self, v: float) -> int:
        """A length of ``v`` sixteenths of a cell, in pixels."""
        return int(round(v * self.c / 16))

    def _fill(self, rgb: tuple[int, int, int]) -> np.ndarray:
        return np.broadcast_to(np.array(rgb, np.uint8)[:, None, None], (3, self.c, self.c)).copy()

    def _digit_scale(self) -> int:
        return max(1, self.c // 8)

    def _digit(self, s: np.ndarray, d: int, top: int, left: int, rgb: tuple[int, int, int]) -> None:
        sc = self._digit_scale()
        mask = np.array([[ch == "#" for ch in row] for row in GLYPHS[d]])
        big = np.kron(mask, np.ones((sc, sc), bool))
        s[:, top:top + big.shape[0], left:left + big.shape[1]][:, big] = np.array(rgb, np.uint8)[:, None]

    def _box(self, s: np.ndarray, y0: int, y1: int, x0: int, x1: int, rgb: tuple[int, int, int]) -> None:
        s[:, y0:y1, x0:x1] = np.array(rgb, np.uint8)[:, None, None]

    def _item(self, s: np.ndarray, code: int, lo: int, hi: int) -> None:
        """Draw item ``code`` as a square ``[lo, hi)`` x ``[lo, hi)`` (outlined when large enough)."""
        if code == EMPTY:
            return
        rgb = TRAY_RGB if code == USED_TRAY else FOOD_RGB[code - FOOD_CODE]
        self._box(s, lo, hi, lo, hi, (20, 20, 20) if hi - lo >= 4 else rgb)
        inset = 1 if hi - lo >= 4 else 0
        self._box(s, lo + inset, hi - inset, lo + inset, hi - inset, rgb)

    def _customer(self, s: np.ndarray, eating: bool) -> None:
        px = self._px
        self._box(s, px(1), px(4), px(10), px(13), SKIN_RGB)
        self._box(s, px(4), px(7), px(9), px(14), EATING_RGB if eating else WAITING_RGB)

    def _cell_background(self, layout: Layout, r: int, col: int) -> np.ndarray:
        """The static picture of cell (r, col): stalls with an empty top, tables with a waiting customer."""
        px = self._px
        p = int(layout.place_of_cell[r, col])
        k = layout.stalls
        if r == 0:
            s = self._fill(HEADER_RGB)
            if (r, col) == (HEADER_STALL_CELL[0], HEADER_STALL_CELL[1] - 1):
                self._box(s, px(3), px(13), px(2), px(14), COUNTER_RGB)
                self._awning(s, (255, 255, 255), (140, 140, 140), px(3), px(7))
            elif (r, col) == (HEADER_TABLE_CELL[0], HEADER_TABLE_CELL[1] - 1):
                self._box(s, px(5), px(13), px(2), px(14), TABLE_RGB)
            return s
        if 0 <= p < k:
            s = self._fill(COUNTER_RGB)
            self._awning(s, STALL_RGB[p], (255, 255, 255), 0, px(4))
            self._digit(s, p + 1, px(5), px(1), (0, 0, 0))
            return s
        if k <= p < layout.tray_return:
            s = self._fill(FLOOR_RGB)
            self._box(s, px(1), px(15), px(1), px(15), TABLE_RGB)
            self._digit(s, p - k + 1, px(5), px(2), (255, 255, 255))
            self._customer(s, eating=False)
            return s
        if p == layout.tray_return:
            s = self._fill(RETURN_RGB)
            self._box(s, px(3), px(13), px(3), px(13), SLOT_RGB)
            return s
        return self._fill(FLOOR_RGB if layout.floor[r, col] else WALL_RGB)

    def _awning(self, s: np.ndarray, rgb: tuple[int, int, int], stripe: tuple[int, int, int], y0: int, y1: int) -> None:
        """Rows ``[y0, y1)`` striped in ``rgb`` and ``stripe``."""
        self._box(s, y0, y1, 0, self.c, rgb)
        w = max(1, self._px(2))
        for x0 in range(w, self.c, 2 * w):
            self._box(s, y0, y1, x0, x0 + w, stripe)

    def _robot(self, heading: int, code: int) -> np.ndarray:
        px = self._px
        s = self._fill(FLOOR_RGB)
        lo, hi = px(2), px(14)
        self._box(s, lo, hi, lo, hi, ROBOT_RGB)
        bar = {0: (lo, px(6), lo, hi), 1: (lo, hi, px(10), hi), 2: (px(10), hi, lo, hi), 3: (lo, hi, lo, px(6))}
        self._box(s, *bar[heading], HEADING_RGB)
        self._item(s, code, px(6), px(10))
        return s


@cache
def _art(stalls: int, tables: int, image_size: int) -> _Art:
    return _Art(Layout.of(stalls, tables), image_size)


# --------------------------------------------------------------------------------------------------
# The batch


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
        self._art = _art(stalls, tables, image_size)
        self.reward = reward
        self.compiled: CompiledReward = compile_reward(reward, EVENT_VALUES)
        self.goal = task_goal(reward)
        """``(g, N_EVENTS)`` bool (`task_goal`)."""
        self._planner = _Planner(stalls, tables, reward)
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
        stall, table, the header digits and the robot painted over it (`_Art`). The places and digits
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
        """Each env's abstract world for `_Planner` (from item kinds ``(n, P)`` of `_kinds`)."""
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


# --------------------------------------------------------------------------------------------------
# The planner over abstract worlds



class _Planner:
    """Breadth-first search over abstract worlds for one reward on one court (module docstring).

    A world is ``(hands, stall x top, table y top, other stalls' items, other tables' items, served,
    fired)``: kinds (`NONE` ... `TR`; table y's top is `TR` while its customer eats), counts ``(FX, FO,
    TR)`` over the other stalls and tables, whether the customer of table y was served, and a bit mask
    of the relevant concrete events fired. A macro ``(op, place, what)`` acts on an event place
    (`STALL` ... `OTHER_TABLE`); ``what`` is the kind a PICK takes from another stall or table (`NONE`:
    fresh food from a stall with an empty top).
    """

    def __init__(self, stalls: int, tables: int, reward: Reward) -> None:
        self.stalls, self.tables = stalls, tables
        terms = term_masks(reward)
        self.weight = sum((coef * mask for coef, _, mask in terms), np.zeros(N_EVENTS))
        """``(N_EVENTS,)``: the reward paid for each concrete event."""
        self.relevant = np.zeros(N_EVENTS, bool)
        for _, _, mask in terms:
            self.relevant |= mask
        possible = np.ones(N_EVENTS, bool)  # what the court can ever fire
        possible[[PICKUP + item * N_PLACES + TRAY_RETURN for item in range(N_ITEMS)]] = False
        for place, count in ((OTHER_STALL, stalls), (OTHER_TABLE, tables)):
            if count == 1:
                possible[[ARRIVE + place, *(base + item * N_PLACES + place for base in (PICKUP, PUTDOWN)
                                            for item in range(N_ITEMS))]] = False
        goal = task_goal(reward)
        self.goal = [int(_bits(row)) for row in goal] if (goal & possible).any(axis=1).all() else []
        """One bit mask per goal row; empty when the task cannot be done (the expert then waits)."""
        self.avoid = int(_bits(self.weight < 0))
        self.avoid_arrive = [c for c in range(N_PLACES) if self.weight[ARRIVE + c] < 0]
        self._relevant_bits = int(_bits(self.relevant))
        self._memo: dict[tuple[Any, ...], tuple[tuple[int, int, int], ...]] = {}

    def first_macros(self, world: tuple[Any, ...]) -> tuple[tuple[int, int, int], ...]:
        """The first macros of the shortest plans from ``world`` (sorted; empty when done or none exists)."""
        if world not in self._memo:
            self._memo[world] = self._search(world, avoid=True) or self._search(world, avoid=False)
        return self._memo[world]

    def _done(self, fired: int) -> bool:
        return bool(self.goal) and all(fired & g for g in self.goal)

    def _search(self, world: tuple[Any, ...], avoid: bool) -> tuple[tuple[int, int, int], ...]:
        if self._done(world[-1]) or not self.goal:
            return ()
        seen = {world}
        frontier: dict[tuple[Any, ...], set[tuple[int, int, int]]] = {world: set()}
        for depth in range(MAX_MACROS):
            layer: dict[tuple[Any, ...], set[tuple[int, int, int]]] = {}
            for w, firsts in frontier.items():
                for macro in self._macros(w):
                    nxt = self._apply(w, macro, avoid)
                    if nxt is None or (nxt in seen and nxt not in layer):
                        continue
                    layer.setdefault(nxt, set()).update(firsts if depth else {macro})
            found = set().union(*(f for w, f in layer.items() if self._done(w[-1])))
            if found:
                return tuple(sorted(found))
            if not layer:
                break
            seen.update(layer)
            frontier = layer
        return ()

    def _macros(self, world: tuple[Any, ...]) -> list[tuple[int, int, int]]:
        hands, _, _, os_, ot, _, fired = world
        out: list[tuple[int, int, int]] = []
        if hands == NONE:
            out += [(PICK, STALL, NONE), (PICK, TABLE, NONE), (PICK, OTHER_STALL, NONE)]
            out += [(PICK, OTHER_STALL, kind) for kind in (FX, FO, TR) if os_[kind - 1]]
            out += [(PICK, OTHER_TABLE, kind) for kind in (FX, FO, TR) if ot[kind - 1]]
        else:
            out += [(PUT, place, NONE) for place in range(N_PLACES)]
        out += [(GO, c, NONE) for c in range(N_PLACES)
                if self.relevant[ARRIVE + c] and not fired >> (ARRIVE + c) & 1 and self._exists(c)]
        if self.weight[INVALID] > 0:
            out.append((FAIL, NONE, NONE))
        return out

    def _exists(self, place: int) -> bool:
        return (place != OTHER_STALL or self.stalls > 1) and (place != OTHER_TABLE or self.tables > 1)

    def _apply(self, world: tuple[Any, ...], macro: tuple[int, int, int], avoid: bool) -> tuple[Any, ...] | None:
        """The world after ``macro``, or None where it cannot be done (or, with ``avoid``, would fire an
        unfired event of negative weight)."""
        hands, sx, tx, os_, ot, served, fired = world
        op, place, what = macro
        events = [INVALID] if op == FAIL else [ARRIVE + place]
        room_s, room_t = self.stalls - 1 - sum(os_), self.tables - 1 - sum(ot)
        if op == PICK:
            if place == STALL:
                hands, sx = sx or FX, NONE
            elif place == TABLE:
                if tx == NONE:
                    return None
                hands, tx = tx, NONE
            elif place == OTHER_STALL and what == NONE:
                if room_s <= 0:
                    return None
                hands = FO
            else:  # take ``what`` from another stall or table (offered only where one lies)
                hands = what
                if place == OTHER_STALL:
                    os_ = _count(os_, what, -1)
                else:
                    ot = _count(ot, what, -1)
            events.append(PICKUP + EVENT_ITEM[hands] * N_PLACES + place)
        elif op == PUT:
            held, hands = hands, NONE
            if place == STALL:
                if sx != NONE:
                    return None
                sx = held
            elif place == TABLE:
                if tx != NONE:
                    return None
                tx, served = (TR, True) if held == FX and not served else (held, served)
            elif place == OTHER_STALL:
                if room_s <= 0:
                    return None
                os_ = _count(os_, held, 1)
            elif place == OTHER_TABLE:
                if room_t <= 0:
                    return None
                ot = _count(ot, held, 1)
            elif held == TR:  # into the tray return
                events.append(COMPLETE)
            events.append(PUTDOWN + EVENT_ITEM[held] * N_PLACES + place)
        bits = sum(1 << e for e in events)
        new = bits & ~fired | (bits & (1 << INVALID))
        if avoid and new & self.avoid:
            return None
        return hands, sx, tx, os_, ot, served, fired | (bits & self._relevant_bits)


def _count(counts: tuple[int, int, int], kind: int, delta: int) -> tuple[int, int, int]:
    out = list(counts)
    out[kind - 1] += delta
    return out[0], out[1], out[2]


def _bits(mask: np.ndarray) -> int:
    return int(np.asarray(mask, bool) @ (1 << np.arange(N_EVENTS, dtype=np.int64)))


# --------------------------------------------------------------------------------------------------
# One episode, and the adapter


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
