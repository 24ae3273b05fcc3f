"""The Atari adapter (`runtime.envs.atari`): preprocessing, the VectorEnv contract the learners rely on,
exact resume, and the event layer wired to the tasks of `knowledge/*.kpr`."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from conftest import ROOT, program_of
from kprlang.ir import Event, Reward, RewardTerm
from runtime.envs import ADAPTERS, to_unit_float
from runtime.envs.atari import GAMES, SCREEN, StepEvents, area_resize, area_weights
from runtime.envs.rewards import compile_reward

GAME_NAMES = tuple(GAMES)


def _adapter(name: str, **params):
    program = program_of(ROOT / "knowledge" / f"{name}.kpr")
    return ADAPTERS[name]({**program.env.params, **params}), program


def test_area_weights_average_blocks_and_rows_sum_to_one():
    w = area_weights(168, 84)  # an integer factor: every output is the mean of two inputs
    assert torch.equal(w, torch.kron(torch.eye(84), torch.full((1, 2), 0.5)))
    for n_in in SCREEN:
        rows = area_weights(n_in, 84)
        assert torch.allclose(rows.sum(dim=1), torch.ones(84), atol=1e-6)
        assert (rows >= 0).all()
    frames = np.full((3, *SCREEN), 77, np.uint8)  # a flat image stays flat, exactly
    assert (area_resize(frames, area_weights(SCREEN[0], 84), area_weights(SCREEN[1], 84)) == 77).all()


@pytest.mark.parametrize("name", GAME_NAMES)
def test_observations_actions_and_scores(name):
    """uint8 (4, 84, 84) stacks; the vocabulary's actions are ale-py's minimal set; rewards are never clipped
    (every score change is one of the game's point values or a sum of them)."""
    adapter, program = _adapter(name)
    env = adapter.make(program.main.reward, 2, 0)
    obs, _ = env.reset()
    assert obs.shape == (2, 4, 84, 84) and obs.dtype == np.uint8
    assert env.single_observation_space == adapter.observation_space
    assert env.single_action_space.n == adapter.n_actions == len(adapter.vocab.action_meanings)
    assert (obs[:, 0] == obs[:, 3]).all()  # a new game's stack is its first frame four times
    x = to_unit_float(obs, env.single_observation_space)
    assert x.dtype == torch.float32 and 0.0 <= float(x.min()) and float(x.max()) <= 1.0
    assert torch.equal(x, torch.from_numpy(obs).float() / 255)  # scaled once, divided by 255, nothing else
    rng = np.random.default_rng(0)
    scores = []
    for _ in range(300):
        _, reward, _, _, info = env.step(rng.integers(adapter.n_actions, size=2))
        assert np.array_equal(reward, info["score"].astype(np.float32))  # main task: reward = score
        scores += [s for s in info["score"] if s]
    points = adapter.vocab.event("points").args[0].values
    assert all(s % math.gcd(*points) == 0 for s in scores)
    if name == "spaceinvaders":
        assert max(scores) > 1  # clipping would have made every one of them 1


def test_same_step_autoreset_and_truncation():
    adapter, program = _adapter("spaceinvaders", max_episode_frames=40)  # 10 agent steps
    env = adapter.make(program.main.reward, 2, 3)
    obs, _ = env.reset()
    for t in range(1, 11):
        last = env.frames.copy()
        obs, _, terminated, truncated, info = env.step(np.zeros(2, np.int64))
        if t < 10:
            assert not truncated.any() and np.array_equal(info["final_obs"], obs)
    assert truncated.all() and not terminated.any()
    assert np.array_equal(info["final_obs"][:, :3], last[:, 1:])  # the ended game's last stack
    assert (obs[:, 0] == obs[:, 3]).all()  # and the next game's first


def test_evaluation_mode_keeps_ended_games_done():
    adapter, program = _adapter("spaceinvaders", max_episode_frames=20)
    env = adapter.make(program.main.reward, 3, 1, autoreset=False)
    env.reset()
    for _ in range(5):
        env.step(np.ones(3, np.int64))
    assert env.done.all()
    frames = env.frames.copy()
    _, reward, terminated, truncated, _ = env.step(np.ones(3, np.int64))
    assert not reward.any() and not terminated.any() and not truncated.any()
    assert np.array_equal(env.frames, frames)


@pytest.mark.parametrize("name", ["roadrunner", "riverraid"])
def test_state_restores_exactly_with_sticky_actions(name):
    """get_state/set_state replay the same observations and rewards (sticky actions are drawn by the env:
    ALE's cloneState does not keep the previous action), resets included."""
    adapter, program = _adapter(name, max_episode_frames=200)
    assert adapter.params["repeat_action_probability"] == 0.25
    env = adapter.make(program.main.reward, 2, 5)
    env.reset()
    rng = np.random.default_rng(1)
    for _ in range(30):
        env.step(rng.integers(adapter.n_actions, size=2))
    state = env.get_state()
    actions = rng.integers(adapter.n_actions, size=(120, 2))
    first = [env.step(a) for a in actions]
    env.set_state(state)
    second = [env.step(a) for a in actions]
    assert any(s[3].any() for s in first)  # the replay crossed a reset
    for a, b in zip(first, second):
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and np.array_equal(a[3], b[3])


@pytest.mark.parametrize("name", GAME_NAMES)
def test_no_game_waits_for_fire_after_a_lost_life(name):
    """A player who presses FIRE while the game starts and NOOP ever after loses every life: the env
    presses FIRE after each lost life (without it River Raid's next jet waited for FIRE or a move
    forever, measured: 8 of 8 such games still on their second jet after 20,000 steps)."""
    adapter, program = _adapter(name)
    env = adapter.make(program.main.reward, 2, 0, autoreset=False)
    env.reset()
    lives_lost = np.zeros(2)
    for t in range(1500):  # measured: every game over within 700 steps; truncation comes at 27,000
        _, _, _, _, info = env.step(np.full(2, 1 if t < 25 else 0))  # River Raid ignores FIRE in its first 80 frames
        lives_lost += info["life_lost"]
        if env.done.all():
            break
    assert env.done.all() and (lives_lost >= 3).all()


def test_same_seed_same_games():
    adapter, program = _adapter("riverraid")
    runs = []
    for _ in range(2):
        env = adapter.make(program.main.reward, 2, 11)
        obs = [env.reset()[0]] + [env.step(np.full(2, 1))[0] for _ in range(40)]
        runs.append(np.stack(obs))
    assert np.array_equal(*runs)


def test_points_are_matched_per_frame_and_life_lost_counts_lives():
    """A 4-frame step that scored 30 and then 60 pays points(30) and points(60), never points(90)."""
    values = GAMES["riverraid"].event_values
    step = StepEvents(rewards=np.array([[30, 0, 60, 0], [0, 0, 0, 0]]),
                      lives=np.array([[4, 4, 4, 4, 4], [4, 4, 3, 3, 3]]), ram=None)

    def reward(*terms: tuple[float, str, dict]) -> np.ndarray:
        r = Reward(terms=tuple(RewardTerm(coef=c, event=Event(name=e, args=a)) for c, e, a in terms))
        return compile_reward(r, values)(step)

    assert reward((1, "points", {"n": 30})).tolist() == [1, 0]
    assert reward((1, "points", {"n": 60}), (1, "points", {"n": 30})).tolist() == [2, 0]
    assert reward((1, "points", {"n": 90})).tolist() == [0, 0]
    assert reward((1, "score", {})).tolist() == [90, 0]
    assert reward((-1, "life_lost", {})).tolist() == [0, -1]
    with pytest.raises(ValueError, match="refuels|no event 'refuels'"):
        compile_reward(Reward(terms=(RewardTerm(coef=1, event=Event(name="refuels")),)), values)


def test_road_runner_seed_task_pays_for_eaten_seeds():
    """T1 of roadrunner.kpr (`seed_eaten`, from the RAM) pays for the seed piles the bird runs over, one a
    pile, while the score of the same steps pays 100 a frame as the game's debt counter runs down."""
    adapter, program = _adapter("roadrunner")
    env = adapter.make(program.tasks["T1"].reward, 2, 0)
    env.reset()
    seeds, score = np.zeros(2), np.zeros(2)
    for _ in range(300):
        _, reward, _, _, info = env.step(np.full(2, adapter.vocab.action_meanings.index("LEFT")))
        seeds += reward
        score += info["score"]
        assert set(np.unique(reward)) <= {0.0, 1.0}
    assert (seeds >= 1).all()
    assert (score >= 100 * seeds).all()  # a streak's pile owes 100, 200, 300 ...: never less than 100 each


def test_river_raid_refuel_task_reads_the_fuel_gauge():
    """T3 of riverraid.kpr (`refuel`) fires while the jet flies over a depot: flying slowly up the river
    and firing (DOWNFIRE, measured: 21 refuelling steps in 400, no life lost) passes the first depots."""
    adapter, program = _adapter("riverraid", repeat_action_probability=0.0)
    env = adapter.make(program.tasks["T3"].reward, 1, 0)
    env.reset()
    refuels = []
    for _ in range(400):
        _, reward, *_ = env.step(np.array([adapter.vocab.action_meanings.index("DOWNFIRE")]))
        refuels.append(float(reward[0]))
    assert set(refuels) <= {0.0, 1.0}
    assert sum(refuels) >= 5


def test_ppo_frames_option_counts_emulator_frames_and_budgets_cap_episodes(tmp_path):
    """`train(ppo, frames = N)` trains N / frame_skip agent steps (the paper's 10M frames are 2.5M steps);
    a budget's episode cap lowers the file's max_episode_frames (and so is part of every artifact key)."""
    from runtime.study.budgets import ATARI_BUDGETS
    from runtime.study.plan import make_plan
    from runtime.study.policies import train_job

    text = (ROOT / "knowledge" / "roadrunner.kpr").read_text().replace("policy = train(ppo)",
                                                                      "policy = train(ppo, frames = 40000)")
    program = program_of(text, str(tmp_path / "roadrunner.kpr"))
    plan = make_plan(program, out=tmp_path / "run", budget="smoke")
    assert plan.budget is ATARI_BUDGETS["smoke"]
    assert plan.adapter.params["max_episode_frames"] == ATARI_BUDGETS["smoke"].env_caps["max_episode_frames"]
    job = train_job(plan, program.main)
    assert job.config.total_steps == 10_000 and job.config.arch == "nature_cnn"
    aux = train_job(plan, program.tasks["T1"])
    assert aux.config.total_steps == ATARI_BUDGETS["smoke"].ppo.total_steps
    paper = ATARI_BUDGETS["paper"]
    assert paper.ppo.total_steps * int(program.env.params["frame_skip"]) == 10_000_000
    assert "max_episode_frames" not in paper.env_caps


def test_the_long_budget_trains_the_vulnerability_curves_stage(tmp_path, monkeypatch):
    """`long`'s policies are the curve's: 122,880 agent steps of a PPO run annealed over 983,040, with
    the curve's seed for each ensemble member (annealed to zero at 122,880, the greedy policy was one
    action in every state). A task naming its own length trains all of it; `cpu`'s keys hold no stop."""
    from runtime.study import policies
    from runtime.study.plan import make_plan
    from runtime.study.policies import train_job

    path = ROOT / "knowledge" / "roadrunner.kpr"
    program = program_of(path, path)
    long_plan, cpu_plan = make_plan(program, out=tmp_path / "a", budget="long"), make_plan(program, out=tmp_path / "b", budget="cpu")
    job = train_job(long_plan, program.main, member=1)
    assert (job.until, job.config.total_steps) == (122_880, 983_040)
    # the curve's config (benchmarks.vulnerability_curve: the cpu preset at --steps, the member's seed)
    assert job.config == dataclasses.replace(cpu_plan.budget.ppo, total_steps=983_040,
                                             seed=cpu_plan.seed_of("policy", "TM", 1))
    assert train_job(long_plan, program.main, adversarial=0.002).until == 122_880
    plain = train_job(cpu_plan, program.main)
    assert plain.until is None and plain.artifact.key != train_job(long_plan, program.main).artifact.key
    text = path.read_text().replace("policy = train(ppo)", "policy = train(ppo, frames = 40000)")
    own = program_of(text, str(tmp_path / "roadrunner.kpr"))
    assert train_job(make_plan(own, out=tmp_path / "c", budget="long"), own.main).until is None

    class Stop(Exception):
        pass

    def learner(*args, **kwargs):
        raise Stop(kwargs["until"], kwargs["checkpoint"])

    monkeypatch.setattr(policies, "train_ppo", learner)
    with pytest.raises(Stop) as called:  # the worker hands the stop to the learner, with the resume file it needs
        policies._train(job)
    assert called.value.args == (122_880, job.resume_path)


@pytest.mark.parametrize("budget", ["cpu", "long"])
def test_the_atari_fusion_heads_learn_a_weak_signal_past_the_prior(budget):
    """Atari PPO policies' distributions are near-uniform (Road Runner's auxiliary policies: top probability
    0.2-0.3 of 18 actions), and at 20 epochs MLP fusion and KPR never left the prior there (the main policy's
    most frequent action in every state, 2026-12-25). Here 66% of the labels are one action and the first
    leaf's logits carry every label at +1.5 over noise of 0.3: the preset's fit must learn it (measured:
    0.97 held out; 0.70, the prior, at 20 epochs)."""
    from runtime.fusion.mlp import MLPFusion
    from runtime.fusion.train import fit_fusion
    from runtime.study.budgets import ATARI_BUDGETS

    g = torch.Generator().manual_seed(0)
    n, actions = 4000, 18
    labels = torch.where(torch.rand(n, generator=g) < 0.66, torch.full((n,), 6), torch.randint(actions, (n,), generator=g))
    logits = 0.3 * torch.randn(n, 2, actions, generator=g)
    logits[torch.arange(n), 0, labels] += 1.5
    probs = logits.softmax(-1)
    model = MLPFusion(n_aux=2, n_actions=actions, hidden=[64, 64], seed=0)
    fit_fusion(model, probs[:3000], None, labels[:3000], ATARI_BUDGETS[budget].fusion,
               torch.nn.functional.cross_entropy)
    with torch.no_grad():
        agreement = float((model(probs[3000:], None).argmax(1) == labels[3000:]).float().mean())
    prior = float((labels[3000:] == 6).float().mean())
    assert agreement > prior + 0.2, (agreement, prior)
    assert ATARI_BUDGETS[budget].distillation_epochs == 20  # the CNN student keeps its 20 epochs (and its keys)
