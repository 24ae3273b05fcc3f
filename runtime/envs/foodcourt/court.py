"""The food court's constants: the grid and its cells, the actions, the item codes, the concrete
events (one flag column each), the main task's reward, and each task reward's masks over the events."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kprlang.ir import Event, Reward, RewardTerm
from kprlang.vocab import FOODCOURT, FOODCOURT_ITEMS, FOODCOURT_PLACES
from runtime.envs.rewards import EventValue, compile_reward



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
