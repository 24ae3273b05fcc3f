"""The scripted expert: a planner over abstract worlds, then shortest paths for the moves."""

from __future__ import annotations

from typing import Any

import numpy as np

from kprlang.ir import Reward
from runtime.envs.foodcourt.court import ARRIVE, COMPLETE, EVENT_ITEM, FAIL, FO, FX, GO, INVALID, MAX_MACROS, NONE, N_EVENTS, N_ITEMS, N_PLACES, OTHER_STALL, OTHER_TABLE, PICK, PICKUP, PUT, PUTDOWN, STALL, TABLE, TR, TRAY_RETURN, task_goal, term_masks


class Planner:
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
