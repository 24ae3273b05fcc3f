"""Game-specific Atari events read from the console's RAM, one value per env per agent step.

An agent step of a batch of ``n`` envs at frame skip ``K`` (4) is given as three arrays:

* ``ram``: uint8 ``(n, K + 1, 128)``, the RAM before the step's first frame (index 0) and after
  each of its ``K`` frames (index ``k`` = after frame ``k``);
* ``rewards``: int64 ``(n, K)``, ``ale.act()``'s return of each frame;
* ``lives``: int64 ``(n, K + 1)``, ``ale.lives()`` before and after each frame.

A `RamEvent` maps them to a float64 ``(n,)`` array. `RAM_EVENTS` holds them by game vocabulary
name and event name. The score- and lives-based events (score, points(n), life_lost) live
elsewhere; this module holds only those that need RAM.

Every address below was found and checked by driving ``ale_py.ALEInterface`` 0.12.1 frame by frame
(``repeat_action_probability`` 0) and comparing the bytes with the rewards and with the screens;
``tests/data/atari/record.py`` records the fixtures ``tests/test_atari_events.py`` checks them on.
"""

from collections.abc import Callable

import numpy as np

RamEvent = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""(ram (n, K + 1, 128) uint8, rewards (n, K) int64, lives (n, K + 1) int64) -> (n,) float64."""

ROADRUNNER_SEED_TIMER = 50
"""Road Runner: a countdown the game reloads to 30 on the frame the bird eats a seed pile."""

RIVERRAID_FUEL = 55
"""River Raid: the fuel gauge, 255 full; the needle on screen follows it."""

RIVERRAID_JET_STATE = 53
"""River Raid: 254 while the jet waits (before take-off, and from the end of an explosion to the
respawn), 66, 68, ..., 126 during take-off (it may hold at 124), 128 while it flies."""

RIVERRAID_WAITING = 254


def roadrunner_seed_eaten(ram: np.ndarray, rewards: np.ndarray, lives: np.ndarray) -> np.ndarray:
    """The number of bird-seed piles the Road Runner ate in the step, float64 ``(n,)``.

    RAM (Road Runner): byte 50 (`ROADRUNNER_SEED_TIMER`) is reloaded to 30 on the frame a pile
    is eaten and counts down by one a frame to 0; a seed is counted on each frame on which it
    rose. Piles lie at least 15 frames apart, so a reload is never missed.

    Why not the score: the game does not pay a pile at once. Byte 54 holds the points still
    owed, in hundreds; eating the ``j``-th pile of a streak adds ``min(j, 10)`` to it (byte 12,
    the streak counter, is ``j`` before the ``j``-th pile, capped at 11), a hit on the coyote adds
    10, and the game pays 100 a frame until byte 54 is 0. So every non-zero frame reward is 100,
    a 4-frame step's score is 100 to 400 whatever was eaten, and the 10th and later piles of a
    streak owe 1000 exactly like the coyote. Byte 12 alone misses the piles once it is capped.

    Verified: over 40,000 recorded frames (random play, seed 1, 20,000 frames; greedy
    look-ahead play, seeds 2 and 3, 4,000 and 16,000 frames, levels 1 and 2) every rise of byte
    50 was a reload to 30 on a frame when byte 54 rose by byte 12's value (or by 10 at the cap,
    or stayed level when the pile was eaten while a debt was being paid), and byte 12 rose with it
    below the cap; every other rise of byte 54 was by 10 with no reload and a different sound
    byte (19 = 18, not 6): the coyote hit. The
    screens show the pile gone one frame after the reload (the screen lags the RAM by a frame).
    """
    timer = ram[:, :, ROADRUNNER_SEED_TIMER].astype(np.int16)
    return (np.diff(timer, axis=1) > 0).sum(axis=1).astype(np.float64)


def riverraid_refuel(ram: np.ndarray, rewards: np.ndarray, lives: np.ndarray) -> np.ndarray:
    """1.0 on a step on which the jet's fuel gauge rose while it flew, else 0.0; float64 ``(n,)``.

    RAM (River Raid): byte 55 (`RIVERRAID_FUEL`) is the gauge: 255 full, it falls by one about
    every 8 frames in flight and rises by 1 or 2 a frame while the jet is over a fuel depot (it
    stops at 255, so a full jet over a depot fires nothing). The game also sets it back to 255 on
    the frame the explosion after a crash ends; on that frame byte 53 (`RIVERRAID_JET_STATE`)
    goes from 128 (flying) to 254 (`RIVERRAID_WAITING`), so rises on frames after which byte 53 is
    254 do not count.

    Verified: over 25,000 recorded frames (random play, seed 1, 6,000 frames; greedy look-ahead
    play, seeds 5, 7 and 11, 8,000, 6,000 and 5,000 frames) the gauge rose by 1 or 2 only, with
    byte 53 at 128, always in runs of a few frames (a run checked on screen had a depot under the
    jet), and every other rise (by 5 to 149) came on a frame after which byte 53 was 254. The
    gauge's needle on screen moves with byte 55 (at the F mark at 255, at the 1/2 mark near 120).
    Shooting a depot (80 points) does not move the gauge, but a step can hold both when the jet
    refuels over a depot and then shoots it (2 steps of 6,250 in those recordings).
    """
    fuel = ram[:, :, RIVERRAID_FUEL].astype(np.int16)
    in_play = ram[:, 1:, RIVERRAID_JET_STATE] != RIVERRAID_WAITING
    return ((np.diff(fuel, axis=1) > 0) & in_play).any(axis=1).astype(np.float64)


RAM_EVENTS: dict[str, dict[str, RamEvent]] = {
    "roadrunner": {"seed_eaten": roadrunner_seed_eaten},
    "riverraid": {"refuel": riverraid_refuel},
    "spaceinvaders": {},
}
"""By game vocabulary name, event name -> `RamEvent`. Space Invaders has none: its events are
read from the score and the lives."""
