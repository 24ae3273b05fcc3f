"""The Atari RAM events on recorded plays (tests/data/atari/*.npz, made by record.py there).

Each fixture is one play of 2,000 frames cut into 500 agent steps of K = 4 frames; the step axis
stands in for the batch axis, so an event maps the whole fixture to a (500,) array. The expected
steps were read off the RAM and checked on the screens when the fixtures were recorded.
"""

import importlib.util

import numpy as np
import pytest

from conftest import ROOT
from runtime.envs.atari_events import RAM_EVENTS, RIVERRAID_FUEL, ROADRUNNER_SEED_TIMER, RamEvent

DATA = ROOT / "tests" / "data" / "atari"
K = 4
STEPS = 500

SEED_STEPS = [285, 291, 296, 300, 335, 343, 359, 394, 431, 472, 479, 495]
"""Road Runner fixture: the steps on which the bird ate a pile (one each)."""
STREAK_DEBT = [1, 2, 3, 4, 5, 6, 7, 1, 1, 1, 2, 3]
"""The points owed (hundreds, RAM byte 54) each of those piles added: a streak of 7, then 1, 1, 3."""
COYOTE_STEP = 461
"""The step on which the coyote was hit: 1000 owed, no pile."""
BIRD_CAUGHT_STEPS = [105, 211]

REFUEL_STEPS = [42, 43, 234, 235, 239, 257, 258, 468, 469, 491, 492]
"""River Raid fixture: the steps on which the gauge rose in flight."""
RESET_STEPS = [134, 190, 424]
"""The steps on which the gauge jumped back to 255 as a crash's explosion ended."""
JET_LOST_STEPS = [153, 210, 444]
DEPOT_SHOT_STEPS = [28, 44, 48, 64, 83, 96, 162, 218, 263, 269, 287, 329, 452, 493]


def _load(game: str) -> dict[str, np.ndarray]:
    with np.load(DATA / f"{game}.npz") as f:
        return {k: f[k] for k in f.files}


def _event(game: str, name: str) -> RamEvent:
    return RAM_EVENTS[game][name]


def _steps(values: np.ndarray) -> list[int]:
    return np.flatnonzero(values).tolist()


@pytest.fixture(scope="module")
def roadrunner() -> dict[str, np.ndarray]:
    return _load("roadrunner")


@pytest.fixture(scope="module")
def riverraid() -> dict[str, np.ndarray]:
    return _load("riverraid")


def test_fixture_shapes(roadrunner, riverraid):
    for d in (roadrunner, riverraid):
        assert d["ram"].shape == (STEPS, K + 1, 128) and d["ram"].dtype == np.uint8
        assert d["rewards"].shape == (STEPS, K) and d["lives"].shape == (STEPS, K + 1)
        assert (d["ram"][1:, 0] == d["ram"][:-1, K]).all()  # a step starts where the last ended


def test_vocabulary():
    assert set(RAM_EVENTS) == {"roadrunner", "riverraid", "spaceinvaders"}
    assert set(RAM_EVENTS["roadrunner"]) >= {"seed_eaten"} and set(RAM_EVENTS["riverraid"]) >= {"refuel"}


def test_seed_eaten_on_the_eaten_piles(roadrunner):
    seeds = _event("roadrunner", "seed_eaten")(roadrunner["ram"], roadrunner["rewards"], roadrunner["lives"])
    assert seeds.shape == (STEPS,) and seeds.dtype == np.float64
    assert _steps(seeds) == SEED_STEPS
    assert set(seeds[SEED_STEPS].tolist()) == {1.0}
    debt = roadrunner["ram"][:, :, 54].astype(int)
    assert [int(np.diff(debt[s]).max()) for s in SEED_STEPS] == STREAK_DEBT
    timer = roadrunner["ram"][SEED_STEPS, 1:, ROADRUNNER_SEED_TIMER]
    assert ((timer == 30).sum(axis=1) == 1).all()  # reloaded to 30 once on each pile's step


def test_seed_eaten_not_the_score(roadrunner):
    """The score pays 100 a frame whatever was eaten: it cannot tell piles from the coyote."""
    rewards = roadrunner["rewards"]
    seeds = _event("roadrunner", "seed_eaten")(roadrunner["ram"], rewards, roadrunner["lives"])
    assert set(rewards[rewards != 0].tolist()) == {100}
    assert int(np.diff(roadrunner["ram"][COYOTE_STEP, :, 54].astype(int)).max()) == 10
    assert rewards[COYOTE_STEP:COYOTE_STEP + 3].sum() == 1000 and not seeds[COYOTE_STEP:COYOTE_STEP + 3].any()
    scored_without_pile = (rewards.sum(axis=1) > 0) & (seeds == 0)
    assert scored_without_pile.sum() > 0
    lost = _steps(roadrunner["lives"][:, K] < roadrunner["lives"][:, 0])
    assert lost == BIRD_CAUGHT_STEPS and not seeds[lost].any()


def test_seed_eaten_counts_piles_per_env():
    """Two piles in one step of one env and none in the other (a hand-made batch)."""
    ram = np.zeros((2, K + 1, 128), dtype=np.uint8)
    ram[0, :, ROADRUNNER_SEED_TIMER] = [29, 30, 29, 30, 29]
    ram[1, :, ROADRUNNER_SEED_TIMER] = [4, 3, 2, 1, 0]
    seeds = _event("roadrunner", "seed_eaten")(ram, np.zeros((2, K), np.int64), np.full((2, K + 1), 3, np.int64))
    assert seeds.tolist() == [2.0, 0.0]


def test_refuel_on_the_gauge_rises_in_flight(riverraid):
    ram = riverraid["ram"]
    refuel = _event("riverraid", "refuel")(ram, riverraid["rewards"], riverraid["lives"])
    assert refuel.shape == (STEPS,) and refuel.dtype == np.float64
    assert _steps(refuel) == REFUEL_STEPS and set(refuel[REFUEL_STEPS].tolist()) == {1.0}
    rose = (np.diff(ram[:, :, RIVERRAID_FUEL].astype(int), axis=1) > 0).any(axis=1)
    assert _steps(rose) == sorted(REFUEL_STEPS + RESET_STEPS)
    assert (ram[RESET_STEPS, K, RIVERRAID_FUEL] == 255).all() and (ram[RESET_STEPS, K, 53] == 254).all()


def test_refuel_is_not_shooting_a_depot(riverraid):
    rewards = riverraid["rewards"]
    refuel = _event("riverraid", "refuel")(riverraid["ram"], rewards, riverraid["lives"])
    assert _steps((rewards == 80).any(axis=1)) == DEPOT_SHOT_STEPS
    assert not refuel[DEPOT_SHOT_STEPS].any() and not rewards[REFUEL_STEPS].any()
    assert _steps(riverraid["lives"][:, K] < riverraid["lives"][:, 0]) == JET_LOST_STEPS


def test_emulator_replays_the_fixtures(roadrunner, riverraid):
    """ALE is deterministic for a seed and actions: replaying 400 frames gives the fixture's RAM."""
    spec = importlib.util.spec_from_file_location("atari_record", DATA / "record.py")
    record = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(record)
    for game, d in (("roadrunner", roadrunner), ("riverraid", riverraid)):
        again = record.replay(game, record.SEEDS[game], d["actions"][: 100 * K])
        for key in ("ram", "rewards", "lives"):
            np.testing.assert_array_equal(again[key], d[key][:100])
