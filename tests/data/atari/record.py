"""Records the Atari fixtures of tests/test_atari_events.py: ``python tests/data/atari/record.py``.

Each fixture ``<game>.npz`` holds one play of ``FRAMES[game]`` emulator frames from a fixed seed,
cut into agent steps of ``K`` frames:

* ``ram``: uint8 ``(T, K + 1, 128)``, the RAM before each step's first frame and after each frame;
* ``rewards``: int64 ``(T, K)``; ``lives``: int64 ``(T, K + 1)``, as ``runtime.envs.atari_events``
  takes them (with the batch axis ``n`` replaced by the step axis ``T``);
* ``actions``: int64 ``(T * K,)``, the ALE action of each frame.

The actions come from a greedy look-ahead player (every ``CHUNK`` frames it plays each candidate
action for ``HORIZON`` frames from a cloned state and keeps the best by `_VALUES`), so the plays
eat seed streaks and fly over fuel depots; it is deterministic from the seed. Replaying
``actions`` from the seed reproduces the RAM exactly (ALE is deterministic).
"""

from collections.abc import Callable
from pathlib import Path

import ale_py
import numpy as np

K = 4
CHUNK = 8
HORIZON = 64
DEATH = 100_000
HERE = Path(__file__).resolve().parent

ROMS = {"roadrunner": "road_runner", "riverraid": "riverraid"}
SEEDS = {"roadrunner": 2, "riverraid": 7}
FRAMES = {"roadrunner": 2_000, "riverraid": 2_000}
CANDIDATES = {  # ALE actions: 0 NOOP, 1 FIRE, 2 UP, 3 RIGHT, 4 LEFT, 5 DOWN, 7 UPLEFT, 9 DOWNLEFT,
    # 11 RIGHTFIRE, 12 LEFTFIRE
    "roadrunner": (4, 7, 9, 2, 5, 3),
    "riverraid": (1, 11, 12, 0, 3, 4),
}


def _riverraid_value(before: np.ndarray, after: np.ndarray, reward: int) -> float:
    """The frame's score plus 20 per unit of fuel gained in flight (RAM bytes 55 and 53)."""
    gain = int(after[55]) - int(before[55]) if after[53] == 128 else 0
    return reward + 20.0 * max(gain, 0)


_VALUES: dict[str, Callable[[np.ndarray, np.ndarray, int], float]] = {
    "roadrunner": lambda before, after, reward: float(reward),
    "riverraid": _riverraid_value,
}


def _crashed(game: str, ram: np.ndarray, lives_before: int, lives: int) -> bool:
    """Whether a look-ahead rollout lost the jet or the bird (River Raid's lives drop ~80 frames
    after the crash, byte 53 turns 254 when its explosion ends)."""
    return lives < lives_before or (game == "riverraid" and ram[53] == 254)


def make_ale(game: str, seed: int) -> ale_py.ALEInterface:
    """An ALE on ``game``'s ROM with the given seed and no sticky actions."""
    ale = ale_py.ALEInterface()
    ale.setLoggerMode(ale_py.LoggerMode.Error)
    ale.setInt("random_seed", seed)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(ale_py.roms.get_rom_path(ROMS[game]))
    return ale


def greedy_actions(game: str, seed: int, frames: int) -> np.ndarray:
    """int64 ``(frames,)``: the greedy look-ahead player's action of each frame."""
    ale = make_ale(game, seed)
    rng = np.random.default_rng(seed)
    value = _VALUES[game]
    actions: list[int] = []
    while len(actions) < frames:
        state, lives_before = ale.cloneState(), ale.lives()
        best = (-np.inf, 0)
        for action in rng.permutation(CANDIDATES[game]):
            ale.restoreState(state)
            total, before = 0.0, ale.getRAM().copy()
            for k in range(HORIZON):
                reward = ale.act(ale_py.Action(int(action)))
                after = ale.getRAM().copy()
                total += value(before, after, reward)
                before = after
                if ale.game_over() or _crashed(game, after, lives_before, ale.lives()):
                    total -= DEATH * (HORIZON - k)
                    break
            best = max(best, (total, int(action)), key=lambda b: b[0])
        ale.restoreState(state)
        for _ in range(CHUNK):
            ale.act(ale_py.Action(best[1]))
            actions.append(best[1])
            if ale.game_over():
                ale.reset_game()
    return np.asarray(actions[:frames], dtype=np.int64)


def replay(game: str, seed: int, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Plays ``actions`` (int ``(T * K,)``) from ``seed``; the fixture's arrays (module docstring)."""
    ale = make_ale(game, seed)
    ram, rewards, lives = [ale.getRAM().copy()], [], [ale.lives()]
    for action in actions:
        rewards.append(ale.act(ale_py.Action(int(action))))
        ram.append(ale.getRAM().copy())
        lives.append(ale.lives())
        if ale.game_over():
            ale.reset_game()
    steps = len(actions) // K
    frame = np.arange(steps)[:, None] * K + np.arange(K + 1)[None, :]  # (T, K + 1) frame indices
    return {
        "ram": np.asarray(ram, dtype=np.uint8)[frame],
        "rewards": np.asarray(rewards, dtype=np.int64)[: steps * K].reshape(steps, K),
        "lives": np.asarray(lives, dtype=np.int64)[frame],
        "actions": np.asarray(actions, dtype=np.int64)[: steps * K],
    }


def main() -> None:
    for game in ROMS:
        actions = greedy_actions(game, SEEDS[game], FRAMES[game])
        np.savez_compressed(HERE / f"{game}.npz", seed=SEEDS[game], **replay(game, SEEDS[game], actions))


if __name__ == "__main__":
    main()
