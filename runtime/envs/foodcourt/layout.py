"""A court's layout (where the stalls, tables and tray return are) and navigation on it."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from functools import cache

import numpy as np

from runtime.envs.foodcourt.court import BACKWARD, DIRS, FORWARD, GRID, N_POSES, STALL_CELLS, TABLE_CELLS, TRAY_RETURN_CELL, TURN_LEFT, TURN_RIGHT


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
