"""The court's pictures: glyphs, colours and the sprites an observation is drawn from."""

from __future__ import annotations

from functools import cache

import numpy as np

from runtime.envs.foodcourt.court import EMPTY, FOOD_CODE, GRID, HEADER_STALL_CELL, HEADER_TABLE_CELL, USED_TRAY
from runtime.envs.foodcourt.layout import Layout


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


class Art:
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
def art(stalls: int, tables: int, image_size: int) -> Art:
    return Art(Layout.of(stalls, tables), image_size)
