"""The food court: dynamics, events, rewards and termination on hand-built episodes, pictures, resume,
settings, the gymnasium env and adapter, and the scripted expert on every task of knowledge/foodcourt.kpr."""

from __future__ import annotations


import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from conftest import ROOT, program_of
import runtime.envs  # noqa: F401  (registers kpr/FoodCourt-v0)
from kprlang.ir import Event, Reward, RewardTerm
from runtime.envs import ADAPTERS
from runtime.envs.foodcourt import FoodCourtBatch, FoodCourtEnv
from runtime.envs.foodcourt.court import (BACKWARD, EMPTY, EVENTS, FOOD_CODE, FORWARD, GRID, INVALID, MAIN_REWARD, NOOP,
                                          PICK_UP, PICKUP, PUT_DOWN, TURN_LEFT, TURN_RIGHT, USED_TRAY, term_masks)

PROGRAM = program_of(ROOT / "knowledge" / "foodcourt.kpr")
TASKS: dict[str, Reward] = {"TM": PROGRAM.main.reward, **{name: t.reward for name, t in PROGRAM.tasks.items()}}
N, E, S, W = range(4)
# Poses facing the places of the default court (3 stalls, 4 tables), as (row, col, heading).
AT_STALL = {1: (2, 1, N), 2: (2, 3, N), 3: (2, 5, N)}
AT_TABLE = {1: (2, 2, S), 2: (2, 4, S), 3: (6, 2, N), 4: (6, 4, N)}
AT_RETURN = (4, 1, W)


def _reward(*terms: tuple[float, str | None, dict[str, str]]) -> Reward:
    return Reward(terms=tuple(RewardTerm(coef=c, event=Event(name=name, args=args) if name else None)
                              for c, name, args in terms))


def _env(reward: Reward = MAIN_REWARD, n: int = 1, stall: int = 1, table: int = 1, **settings) -> FoodCourtBatch:
    """An evaluation batch instructed with ``stall`` and ``table`` (small pictures: the dynamics do not
    depend on their size)."""
    settings.setdefault("image_size", 64)
    env = FoodCourtBatch(n, reward, seed=0, autoreset=settings.pop("autoreset", False), **settings)
    env.reset(options={"stall": stall, "table": table})
    return env


def _put(env: FoodCourtBatch, pose: tuple[int, int, int], i: int = 0) -> None:
    """Place robot i by hand (no step, so no arrive)."""
    env.pos[i], env.heading[i] = pose[:2], pose[2]


def _step(env: FoodCourtBatch, action: int) -> tuple[float, set[str], bool, bool, dict]:
    """Step env 0 with ``action`` (every other env NOOPs); its reward, fired events as text, flags, info."""
    actions = np.full(env.num_envs, NOOP)
    actions[0] = action
    _, r, term, trunc, info = env.step(actions)
    return float(r[0]), _fired(info), bool(term[0]), bool(trunc[0]), info


def _fired(info: dict, i: int = 0) -> set[str]:
    """The events env i fired, as ``pickup(food, stall)``, ``invalid``."""
    return {f"{name}({', '.join(args.values())})" if args else name
            for (name, args), on in zip(EVENTS, info["events"].flags[i]) if on}


# --------------------------------------------------------------------------------------------------
# Dynamics, events and rewards


def test_the_main_task_pays_each_stage_once_then_completes_and_ends():
    env = _env(eat_steps=3)
    _put(env, AT_STALL[1])
    r, fired, term, _, _ = _step(env, PICK_UP)
    assert fired == {"pickup(food, stall)"} and r == pytest.approx(10 - 0.1) and not term
    assert env.hands[0] == FOOD_CODE + 0  # food of stall 1
    _put(env, AT_TABLE[1])
    r, fired, *_ = _step(env, PUT_DOWN)
    assert fired == {"putdown(food, table)"} and r == pytest.approx(10 - 0.1) and env.eat_timer[0] == 3
    r, fired, *_ = _step(env, PICK_UP)  # the customer eats: nothing may be taken
    assert fired == {"invalid"} and r == pytest.approx(-5 - 0.1) and env.hands[0] == EMPTY
    for _ in range(2):
        r, fired, *_ = _step(env, NOOP)
        assert fired == set() and r == pytest.approx(-0.1)
    assert env.tops[0, 3 + 0] == USED_TRAY and env.eat_timer[0] == 0  # eaten after eat_steps = 3 steps
    r, fired, *_ = _step(env, PICK_UP)
    assert fired == {"pickup(tray, table)"} and r == pytest.approx(10 - 0.1)
    _put(env, AT_RETURN)
    r, fired, term, trunc, info = _step(env, PUT_DOWN)
    assert fired == {"putdown(tray, tray_return)", "complete"} and r == pytest.approx(10 + 20 - 0.1)
    assert term and not trunc and info["success"][0] and env.done[0]
    r, fired, term, trunc, _ = _step(env, PICK_UP)  # an ended episode ignores its action and pays nothing
    assert r == 0 and fired == set() and not term and not trunc and env.t[0] == 7


@pytest.mark.parametrize("eat_steps", [1, 4])
def test_eating_takes_eat_steps_and_nothing_can_be_taken_meanwhile(eat_steps):
    env = _env(eat_steps=eat_steps, stall=2, table=3)
    env.hands[0] = FOOD_CODE + 1  # food of stall 2
    _put(env, AT_TABLE[3])
    _step(env, PUT_DOWN)
    for _ in range(eat_steps - 1):
        assert env.tops[0, 3 + 2] == FOOD_CODE + 1
        assert _step(env, PICK_UP)[1] == {"invalid"}
    assert env.tops[0, 3 + 2] == FOOD_CODE + 1
    _step(env, NOOP)
    assert env.tops[0, 3 + 2] == USED_TRAY
    assert _step(env, PICK_UP)[1] == {"pickup(tray, table)"} and env.hands[0] == USED_TRAY


def test_events_fire_only_the_first_time_so_rewards_cannot_be_farmed():
    env = _env(_reward((10, "pickup", {"item": "food", "place": "stall"}), (10, "putdown", {"item": "food"}),
                       (10, "arrive", {"place": "stall"}), (20, "complete", {}), (-0.1, None, {})))
    _put(env, (3, 1, N))
    r, fired, *_ = _step(env, FORWARD)  # now facing stall 1
    assert fired == {"arrive(stall)"} and r == pytest.approx(9.9)
    assert _step(env, TURN_RIGHT)[1] == set() and _step(env, TURN_LEFT)[1] == set()  # faces it again: no second arrive
    assert _step(env, PICK_UP)[1] == {"pickup(food, stall)"}
    r, fired, *_ = _step(env, PUT_DOWN)  # back onto its own stall's top
    assert fired == {"putdown(food, stall)"} and r == pytest.approx(9.9) and env.tops[0, 0] == FOOD_CODE
    for action in (PICK_UP, PUT_DOWN, PICK_UP, PUT_DOWN):
        r, fired, *_ = _step(env, action)
        assert fired == set() and r == pytest.approx(-0.1)
    _step(env, PICK_UP)
    _put(env, AT_STALL[2])
    r, fired, *_ = _step(env, PUT_DOWN)  # the same item, another place: a new (item, place)
    assert fired == {"putdown(food, other_stall)"} and r == pytest.approx(9.9) and env.tops[0, 1] == FOOD_CODE
    assert _step(env, PICK_UP)[1] == {"pickup(food, other_stall)"} and env.hands[0] == FOOD_CODE  # its own food


def test_food_at_the_wrong_table_or_from_the_wrong_stall_is_not_eaten():
    env = _env(stall=1, table=1)
    _put(env, AT_STALL[1])
    _step(env, PICK_UP)
    _put(env, AT_TABLE[2])
    r, fired, *_ = _step(env, PUT_DOWN)  # the right food, the wrong table
    assert fired == {"putdown(food, other_table)"} and r == pytest.approx(-0.1) and env.eat_timer[0] == 0
    assert _step(env, PICK_UP)[1] == {"pickup(food, other_table)"}
    env.hands[0] = FOOD_CODE + 1  # the wrong food, the right table
    _put(env, AT_TABLE[1])
    r, fired, *_ = _step(env, PUT_DOWN)
    assert fired == {"putdown(other_food, table)"} and env.eat_timer[0] == 0 and not env.served[0]
    assert _step(env, PICK_UP)[1] == {"pickup(other_food, table)"}  # taken back, uneaten


def test_the_main_task_pays_stage_2_only_for_the_instructed_food_on_the_instructed_table():
    """Food of a stall that was not instructed, put on table y, pays nothing and serves no one; the real
    delivery after it pays stage 2 (version 1 of the court paid +10 for the wrong food, then nothing)."""
    env = _env(stall=1, table=1, eat_steps=2)
    _put(env, AT_STALL[2])
    r, fired, *_ = _step(env, PICK_UP)
    assert fired == {"pickup(other_food, other_stall)"} and r == pytest.approx(-0.1)
    _put(env, AT_TABLE[1])
    r, fired, *_ = _step(env, PUT_DOWN)
    assert fired == {"putdown(other_food, table)"} and r == pytest.approx(-0.1) and not env.served[0]
    r, fired, *_ = _step(env, PICK_UP)
    assert fired == {"pickup(other_food, table)"} and r == pytest.approx(-0.1)
    _put(env, AT_STALL[1])  # the wrong food parked on stall x and taken again is still the wrong food
    assert _step(env, PUT_DOWN)[1] == {"putdown(other_food, stall)"}
    r, fired, *_ = _step(env, PICK_UP)
    assert fired == {"pickup(other_food, stall)"} and r == pytest.approx(-0.1)
    _put(env, AT_RETURN)
    _step(env, PUT_DOWN)  # discarded
    _put(env, AT_STALL[1])
    r, fired, *_ = _step(env, PICK_UP)
    assert fired == {"pickup(food, stall)"} and r == pytest.approx(10 - 0.1)
    _put(env, AT_TABLE[1])
    r, fired, *_ = _step(env, PUT_DOWN)
    assert fired == {"putdown(food, table)"} and r == pytest.approx(10 - 0.1) and env.served[0]
    for _ in range(2):
        _step(env, NOOP)
    r, fired, *_ = _step(env, PICK_UP)
    assert fired == {"pickup(tray, table)"} and r == pytest.approx(10 - 0.1)


def test_a_tray_carried_to_another_table_and_back_pays_stage_3_once():
    env = _env(stall=1, table=1, eat_steps=1)
    env.hands[0] = FOOD_CODE
    _put(env, AT_TABLE[1])
    _step(env, PUT_DOWN)
    _step(env, NOOP)
    assert _step(env, PICK_UP)[0] == pytest.approx(10 - 0.1)
    _put(env, AT_TABLE[2])
    assert _step(env, PUT_DOWN)[1] == {"putdown(tray, other_table)"}
    assert _step(env, PICK_UP)[1] == {"pickup(tray, other_table)"}
    _put(env, AT_TABLE[1])
    assert _step(env, PUT_DOWN)[1] == {"putdown(tray, table)"}
    r, fired, *_ = _step(env, PICK_UP)
    assert fired == set() and r == pytest.approx(-0.1)


INVALID_CASES = {
    "put down with empty hands": (AT_TABLE[1], EMPTY, PUT_DOWN),
    "pick up with full hands": (AT_STALL[1], FOOD_CODE, PICK_UP),
    "pick up facing the floor": ((4, 3, N), EMPTY, PICK_UP),
    "pick up facing a wall": ((6, 3, S), EMPTY, PICK_UP),
    "put down facing a wall": ((6, 3, S), FOOD_CODE, PUT_DOWN),
    "pick up at the tray return": (AT_RETURN, EMPTY, PICK_UP),
    "pick up from an empty table": (AT_TABLE[2], EMPTY, PICK_UP),
    "put down on an occupied table": (AT_TABLE[4], FOOD_CODE + 2, PUT_DOWN),
}


@pytest.mark.parametrize("case", INVALID_CASES)
def test_an_unaffordable_pick_up_or_put_down_costs_5_and_changes_nothing(case):
    pose, held, action = INVALID_CASES[case]
    env = _env()
    env.tops[0, 3 + 3] = FOOD_CODE  # something on table 4
    env.hands[0] = held
    _put(env, pose)
    before = {k: v for k, v in env.get_state().items() if k not in ("t", "seen", "rng")}
    r, fired, term, *_ = _step(env, action)
    assert fired == {"invalid"} and r == pytest.approx(-5 - 0.1) and not term
    after = env.get_state()
    assert all(np.array_equal(v, after[k]) for k, v in before.items())
    assert _step(env, action)[1] == {"invalid"} and env.seen[0, INVALID]  # every time, not only the first


def test_moves_are_blocked_by_furniture_and_walls_and_turns_are_90_degrees():
    env = _env()
    _put(env, AT_TABLE[1])  # (2, 2) facing table 1 south
    _step(env, FORWARD)
    assert tuple(env.pos[0]) == (2, 2)
    _step(env, BACKWARD)  # against the heading: north is stall-wall row 1
    assert tuple(env.pos[0]) == (2, 2)
    _step(env, TURN_LEFT)
    assert env.heading[0] == E
    _step(env, FORWARD)
    assert tuple(env.pos[0]) == (2, 3)
    for _ in range(4):
        _step(env, TURN_RIGHT)
    assert env.heading[0] == E


# --------------------------------------------------------------------------------------------------
# Termination


@pytest.mark.parametrize("task, pose, actions, ends", [
    ("T1", (3, 1, N), [FORWARD], True),  # arrives at stall x (1)
    ("T1", (3, 3, N), [FORWARD], False),  # stall 2 is another stall
    ("T3", (4, 2, W), [FORWARD], True),
    ("T4", AT_STALL[1], [PICK_UP], True),
    ("TM", AT_STALL[1], [PICK_UP], False),  # the main task ends only with complete
    ("T10", AT_STALL[1], [PICK_UP, PUT_DOWN], True),
    ("T8", AT_STALL[2], [PICK_UP], False),
])
def test_an_episode_terminates_when_its_task_is_done(task, pose, actions, ends):
    env = _env(TASKS[task])
    _put(env, pose)
    results = [_step(env, a) for a in actions]
    assert all(not term for _, _, term, _, _ in results[:-1])
    _, _, term, trunc, info = results[-1]
    assert term == ends and info["success"][0] == ends and not trunc


def test_a_reward_of_several_goals_ends_when_all_fired_and_one_without_goals_only_truncates():
    both = _reward((10, "pickup", {"item": "food", "place": "stall"}),
                   (10, "putdown", {"item": "food", "place": "table"}), (-1, "invalid", {}), (-0.1, None, {}))
    env = _env(both)
    _put(env, AT_STALL[1])
    assert not _step(env, PICK_UP)[2]
    _put(env, AT_TABLE[1])
    assert _step(env, PUT_DOWN)[2]
    env = _env(_reward((-5, "invalid", {}), (-0.1, None, {})), max_steps=4)
    _put(env, AT_STALL[1])
    flags = [_step(env, PICK_UP)[2:4] for _ in range(4)]
    assert flags == [(False, False)] * 3 + [(False, True)]
    assert env.done[0]


def test_truncation_after_max_steps_is_no_success():
    env = _env(max_steps=5)
    results = [_step(env, NOOP) for _ in range(5)]
    assert [trunc for *_, trunc, _ in results] == [False] * 4 + [True]
    assert not any(term for _, _, term, _, _ in results) and not results[-1][4]["success"][0]


def test_autoreset_restarts_an_ended_episode_at_once_and_reports_its_last_observation():
    env = _env(TASKS["T1"], n=2, autoreset=True)
    _put(env, (3, 1, N))
    obs, r, term, trunc, info = env.step(np.array([FORWARD, NOOP]))
    assert term.tolist() == [True, False] and info["success"].tolist() == [True, False]
    assert env.t[0] == 0 and not env.seen[0].any() and env.t[1] == 1  # a new episode, the other plays on
    assert not np.array_equal(info["final_obs"][0], obs[0]) and np.array_equal(info["final_obs"][1], obs[1])
    assert np.array_equal(obs, env._obs())


# --------------------------------------------------------------------------------------------------
# Resume, pictures, settings


def test_get_state_and_set_state_restore_exactly():
    env = FoodCourtBatch(8, TASKS["T4"], seed=3, autoreset=True, image_size=64)
    env.reset()
    rng = np.random.default_rng(0)
    for a in rng.integers(7, size=(30, 8)):
        env.step(a)
    state = env.get_state()
    plan = rng.integers(7, size=(40, 8))

    def run() -> list:
        out = [env.expert_actions()]
        for a in plan:
            obs, r, term, trunc, info = env.step(a)
            out += [obs, r, term, trunc, info["final_obs"], info["events"].flags]
        return out

    first = run()
    env.set_state(state)
    second = run()
    assert all(np.array_equal(x, y) for x, y in zip(first, second))
    bad = dict(state, tops=state["tops"][:, :2])
    with pytest.raises(ValueError, match="'tops'"):
        env.set_state(bad)


def test_observations_are_rgb_frames_that_show_the_instruction_the_robot_and_its_load():
    env = FoodCourtBatch(2, MAIN_REWARD, seed=5, autoreset=False)
    obs, _ = env.reset(options={"stall": 1, "table": 2})
    assert obs.shape == (2, 3, 128, 128) and obs.dtype == np.uint8
    assert env.observation_space.contains(obs) and env.single_observation_space.contains(obs[0])
    assert obs.min() < 30 and obs.max() > 230  # the full range in use
    cell = 128 // GRID
    other, _ = env.reset(seed=5, options={"stall": 3, "table": 2})
    same_seed, _ = env.reset(seed=5, options={"stall": 1, "table": 2})
    differ = (other != same_seed).any(axis=(0, 1))
    assert differ.any() and not differ[cell:].any()  # the instructed stall shows in the header only
    third, _ = env.reset(seed=5, options={"stall": 1, "table": 4})
    assert (third != same_seed).any(axis=(0, 1))[:cell].any()
    env.hands[0] = FOOD_CODE
    loaded = env._obs()
    r, c = env.pos[0]
    changed = np.argwhere((loaded[0] != third[0]).any(axis=0))
    assert len(changed) and (changed // cell == (r, c)).all()  # the food shows on the robot, nowhere else
    env.hands[0] = FOOD_CODE + 1
    assert not np.array_equal(env._obs(), loaded)  # food of another stall looks different


BAD_SETTINGS = [
    ({"image_size": 56}, "image_size=56 is too small for the layout"),
    ({"image_size": 100}, "image_size=100 must be a multiple of 8"),
    ({"stalls": 5}, "stalls=5"),
    ({"stalls": 0}, "stalls=0"),
    ({"tables": 7}, "tables=7"),
    ({"eat_steps": 0}, "eat_steps"),
    ({"max_steps": 0}, "max_steps"),
    ({"num_envs": 0}, "num_envs"),
]


@pytest.mark.parametrize("settings, message", BAD_SETTINGS)
def test_bad_settings_are_refused_by_name(settings, message):
    kwargs = {"num_envs": 1, **settings}
    with pytest.raises(ValueError, match=message):
        FoodCourtBatch(kwargs.pop("num_envs"), MAIN_REWARD, **kwargs)


@pytest.mark.parametrize("options, message", [
    ({"stall": 5}, "instructed stall 5 does not exist: this court has stalls 1-3"),
    ({"table": 0}, "instructed table 0 does not exist: this court has tables 1-4"),
    ({"room": 1}, "unknown reset option 'room'"),
])
def test_bad_reset_options_are_refused_by_name(options, message):
    env = FoodCourtBatch(1, MAIN_REWARD, image_size=64)
    with pytest.raises(ValueError, match=message):
        env.reset(options=options)


def test_event_terms_match_what_their_arguments_name():
    (_, _, any_food), (_, _, nowhere) = term_masks(_reward((1, "pickup", {"item": "food"}),
                                                          (1, "pickup", {"item": "food", "place": "kitchen"})))
    assert np.flatnonzero(any_food).tolist() == list(range(PICKUP, PICKUP + 5)) and not nowhere.any()
    with pytest.raises(ValueError, match="reach"):
        FoodCourtBatch(1, _reward((1, "reach", {})), image_size=64)


# --------------------------------------------------------------------------------------------------
# The expert, the random policy, gymnasium, the adapter


def _rollout(env: FoodCourtBatch, policy) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run an evaluation batch to the end: per episode success, length and return."""
    success = np.zeros(env.num_envs, bool)
    total = np.zeros(env.num_envs)
    while not env.done.all():
        _, r, _, _, info = env.step(policy())
        success |= info["success"]
        total += r
    return success, env.t.copy(), total


@pytest.mark.parametrize("task", list(TASKS))
def test_the_expert_does_every_task_in_every_episode(task, capsys):
    env = FoodCourtBatch(200, TASKS[task], seed=11, autoreset=False)
    env.reset()
    success, length, total = _rollout(env, env.expert_actions)
    assert success.all(), f"{task}: the expert failed {np.flatnonzero(~success).tolist()}"
    assert not env.seen[:, INVALID].any()  # it never acts on what does not afford it
    paid = np.array([t.coef for t in TASKS[task].event_terms if t.coef > 0]).sum()
    assert np.allclose(total, paid + TASKS[task].constant * length, atol=1e-3)  # every goal paid, nothing lost
    with capsys.disabled():
        print(f"\n[foodcourt] expert {task}: success {success.mean():.0%}, mean length {length.mean():.2f}")


def test_the_expert_avoids_negative_events_and_is_a_function_of_the_state():
    reward = _reward((10, "arrive", {"place": "table"}), (-10, "arrive", {"place": "other_table"}),
                     (-10, "arrive", {"place": "other_stall"}), (-0.1, None, {}))
    env = FoodCourtBatch(200, reward, seed=4, autoreset=False, image_size=64)
    env.reset()
    state = env.get_state()
    actions = env.expert_actions()
    env.set_state(state)
    assert np.array_equal(env.expert_actions(), actions)
    success, _, _ = _rollout(env, env.expert_actions)
    assert success.all() and not env.seen[:, [3, 4]].any()  # never faced another stall or table


@pytest.mark.parametrize("stalls, tables", [(1, 1), (4, 6)])
def test_the_expert_copes_with_the_smallest_and_largest_courts(stalls, tables):
    for task in ("TM", "T8", "T12"):  # T8 with one stall: the food must wait until the customer has eaten
        env = FoodCourtBatch(50, TASKS[task], seed=2, autoreset=False, image_size=64, stalls=stalls, tables=tables,
                             eat_steps=3)
        env.reset()
        assert _rollout(env, env.expert_actions)[0].all(), task


def test_a_random_policy_rarely_completes_the_main_task(capsys):
    env = FoodCourtBatch(200, MAIN_REWARD, seed=12, autoreset=False, image_size=64)
    env.reset()
    rng = np.random.default_rng(0)
    success, length, total = _rollout(env, lambda: rng.integers(7, size=200))
    assert success.mean() < 0.5 and (length[~success] == 1000).all()
    with capsys.disabled():
        print(f"\n[foodcourt] random TM: completion {success.mean():.1%} over 200 episodes, "
              f"mean return {total.mean():.1f}")


def test_the_gymnasium_env_is_registered_passes_the_checker_and_renders():
    env = gymnasium.make("kpr/FoodCourt-v0", render_mode="rgb_array", image_size=64)
    check_env(env.unwrapped, skip_render_check=False)
    obs, _ = env.reset(seed=1, options={"stall": 2, "table": 3})
    assert env.observation_space.contains(obs) and env.action_space.n == 7
    assert env.render().shape == (64, 64, 3) and np.array_equal(env.render(), obs.transpose(1, 2, 0))
    batch = env.unwrapped._batch
    events, done = [], False
    while not done:
        obs, r, term, trunc, info = env.step(int(batch.expert_actions()[0]))
        events += info["events"]
        done = term or trunc
    assert term and info["success"] and {"name": "complete", "args": {}} in events
    assert {"name": "pickup", "args": {"item": "food", "place": "stall"}} in events
    assert isinstance(FoodCourtEnv().observation_space, gymnasium.spaces.Box)


def test_the_adapter_builds_batches_from_the_knowledge_files_settings():
    adapter = ADAPTERS["foodcourt"](PROGRAM.env.params)
    assert adapter.observation_space.shape == (3, 128, 128) and adapter.max_episode_steps == 1000
    assert adapter.n_actions == 7 and adapter.state_encoder == "conv" and adapter.has_success
    env = adapter.make(TASKS["T1"], num_envs=3, seed=0, autoreset=True)
    assert env.single_observation_space == adapter.observation_space and env.max_steps == 1000
    assert env.layout.stalls == 3 and env.layout.tables == 4 and env.eat_steps == 10
    env.reset()
    terminated = np.zeros(3, bool)
    while not terminated.any():
        _, _, terminated, _, info = env.step(env.expert_actions())
    assert np.array_equal(adapter.success(info, terminated), terminated)
    env = adapter.make(MAIN_REWARD, num_envs=2, seed=0, autoreset=False)
    env.reset(options={"stall": 1, "table": 1})
    env.hands[:] = FOOD_CODE
    _put(env, AT_TABLE[1], 0)
    _put(env, AT_TABLE[2], 1)
    _, _, _, _, info = env.step(np.array([PUT_DOWN, PUT_DOWN]))
    assert set(adapter.failure_modes) == {"wrong_table"}
    assert adapter.failures(info)["wrong_table"].tolist() == [False, True]
    small = ADAPTERS["foodcourt"]({"image_size": 64, "stalls": 2})
    assert small.observation_space.shape == (3, 64, 64) and small.make(MAIN_REWARD, 1, 0).layout.stalls == 2
