"""A Stable-Baselines3 policy recycled by ``checkpoint("sb3.zip")`` decides inside a run exactly as SB3's
``model.predict(obs, deterministic=True)`` does on the env's own observations.

tests/test_ecosystem.py checks the loader alone, on observations as the env emits them. A run feeds its
policies what it stores instead: a user env's float observations mapped into [0, 1]
(`runtime.envs.user.to_unit_box`, affinely where both bounds are finite, by the logistic function where
they are not), a uint8 frame divided by 255 at the network. Here the env itself judges every decision the run
makes: each step reports ``agree`` when the action it is given is the one SB3's own ``predict`` takes on
the observation it emitted last, else ``disagree``; the main task's reward is ``agree - disagree``, so the
benign evaluation of the main policy returns every episode's length if and only if every decision of it
agreed. The models are untrained (seeded random weights: the point is identical decisions, not good ones).
Each study runs at the smoke budget in this process (`run_study`, one worker), a few seconds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys

import numpy as np
import pytest
import torch
from stable_baselines3 import DQN, PPO

from conftest import program_of
from runtime import load_policy
from runtime.study.budgets import FAMILIES
from runtime.envs.user import budget_family
from runtime.study import run_study

STEPS = 25
"""Every episode's length: the envs never terminate, ``max_episode_steps`` truncates them."""

EPISODES = 8
"""Evaluation episodes per cell (``--episodes``)."""

ENVS = '''
"""Envs that judge the decisions they are given (see tests/test_recycled_in_run.py)."""

from pathlib import Path

import gymnasium
import numpy as np
from gymnasium import spaces

HERE = Path(__file__).parent


class Judged(gymnasium.Env):
    """Each step reports `agree` when the action is what the SB3 model in sb3.zip beside this file
    decides, by predict(obs, deterministic=True), on the observation emitted last; else `disagree`."""

    algorithm = "DQN"

    def __init__(self):
        self.action_space = spaces.Discrete(3)
        self.model = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.obs = self.first()
        return self.obs, {"events": []}

    def step(self, action):
        if self.model is None:  # loaded on first use: the test builds the model from an instance
            import stable_baselines3

            self.model = getattr(stable_baselines3, self.algorithm).load(HERE / "sb3.zip", device="cpu")
        expected = int(self.model.predict(self.obs, deterministic=True)[0])
        self.obs = self.next(int(action))
        return self.obs, 0.0, False, False, {"events": [{"name": "agree" if int(action) == expected else "disagree"}]}


class Bounded(Judged):
    """Four floats in finite bounds, none of them [0, 1]; an action pushes them one way or another."""

    observation_space = spaces.Box(np.array([-2, -1, 0, -5], np.float32), np.array([3, 1, 10, 5], np.float32))

    def first(self):
        return self.np_random.uniform(self.observation_space.low, self.observation_space.high).astype(np.float32)

    def next(self, action):
        space = self.observation_space
        push = (action - 1) * 0.1 * (space.high - space.low)
        noise = self.np_random.normal(0.0, 0.1, 4) * (space.high - space.low)
        return np.clip(self.obs + push + noise, space.low, space.high).astype(np.float32)


class Open(Judged):
    """Two bounded floats and two unbounded ones (CartPole's layout), the unbounded ones within a few
    units of 0, as CartPole's velocities are."""

    observation_space = spaces.Box(np.array([-2, -np.inf, 0, -np.inf], np.float32),
                                   np.array([3, np.inf, 10, np.inf], np.float32))

    def first(self):
        return np.array([self.np_random.uniform(-2, 3), self.np_random.normal(), self.np_random.uniform(0, 10),
                         self.np_random.normal()], np.float32)

    def next(self, action):
        x = self.obs.astype(np.float64)
        x[[0, 2]] = np.clip(x[[0, 2]] + (action - 1) * np.array([0.5, 1.0]) + self.np_random.normal(0, 0.5, 2),
                            [-2, 0], [3, 10])
        x[[1, 3]] = 0.7 * x[[1, 3]] + 0.3 * (action - 1) + self.np_random.normal(0, 0.8, 2)
        return x.astype(np.float32)


class Frames(Judged):
    """Random uint8 frames (channel-first), an action brightening one of three bands."""

    algorithm = "PPO"
    observation_space = spaces.Box(0, 255, (3, 64, 64), np.uint8)

    def first(self):
        return self.np_random.integers(0, 256, (3, 64, 64), dtype=np.uint8)

    def next(self, action):
        frame = self.np_random.integers(0, 200, (3, 64, 64), dtype=np.uint8)
        frame[:, 20 * action:20 * action + 20] += 55
        return frame


def uniform(obs):
    return np.full((len(obs), 3), 1.0 / 3.0)
'''

KPR = """env judged {{
    entry = "judged_envs:{entry}"
    actions = [left, stay, right]
    observation = {kind}
    max_episode_steps = {steps}
    event agree "the action is the one SB3's predict takes on the observation"
    event disagree "it is another"
}}
main TM "take SB3's decisions" {{
    reward = agree - disagree
    policy = checkpoint("sb3.zip")
}}
task U "any" {{
    reward = agree
    policy = rule("judged_envs:uniform")
}}
rules r {{ r1: TM -> U }}
experiment {{ methods = [main], levels = [r], attacks = [fgsm], targets = [main] }}
"""

CASES = {"finite bounds": ("Bounded", "vector", DQN, "MlpPolicy"),
         "infinite bounds": ("Open", "vector", DQN, "MlpPolicy"),
         "image": ("Frames", "image", PPO, "CnnPolicy")}
"""Per case: the env class, its ``observation`` kind, the SB3 model."""


@pytest.fixture
def envs(tmp_path, monkeypatch):
    """The judging envs' module in ``tmp_path`` (imported from there, forgotten afterwards)."""
    (tmp_path / "judged_envs.py").write_text(ENVS)
    monkeypatch.syspath_prepend(str(tmp_path))
    import judged_envs

    yield judged_envs
    sys.modules.pop("judged_envs", None)


@pytest.mark.e2e
@pytest.mark.parametrize("case", list(CASES))
def test_a_recycled_sb3_policy_decides_inside_a_run_as_sb3s_predict(case, envs, tmp_path, monkeypatch):
    entry, kind, algorithm, policy = CASES[case]
    env = getattr(envs, entry)()
    torch.manual_seed(0)
    options = {"n_steps": 64, "batch_size": 32} if algorithm is PPO else {}
    model = algorithm(policy, env, seed=0, device="cpu", **options)
    model.save(tmp_path / "sb3.zip")
    (tmp_path / "judged.kpr").write_text(KPR.format(entry=entry, kind=kind, steps=STEPS))
    program = program_of(tmp_path / "judged.kpr")
    # The smoke budget in one process: its evaluation's two cells would start two worker processes
    # (each importing torch and SB3) for a few hundred decisions.
    budget = dataclasses.replace(FAMILIES[budget_family(program.env.vocab)]["smoke"], train_workers=1)
    out = tmp_path / "run"
    results = run_study(program, out, budget, episodes=EPISODES, progress=False)
    benign = next(r for r in results.rows if r.method == "main" and r.attack == "none")
    assert (benign.mean_return, benign.episodes) == (STEPS, EPISODES), benign  # every decision agreed
    # the recycled file is named with its digest where a user looks: results.json, report.md, run.log
    digest = hashlib.sha256((tmp_path / "sb3.zip").read_bytes()).hexdigest()
    assert results.recycled["TM"] == {"source": "checkpoint", "path": str((tmp_path / "sb3.zip").resolve()), "sha256": digest}
    said = f"TM: checkpoint {(tmp_path / 'sb3.zip').resolve()} (sha256 {digest[:16]})"
    assert said in (out / "report.md").read_text() and said.split(": ", 1)[1] in (out / "run.log").read_text()

    # The same decisions from Python, on the env's own observations mapped as the run maps them.
    monkeypatch.chdir(tmp_path.parent)
    loaded = load_policy(out, "main", budget=budget)
    raw = np.stack([env.reset(seed=s)[0] for s in range(64)])
    assert np.array_equal(loaded.act(loaded.from_native(raw)), model.predict(raw, deterministic=True)[0])
    x = loaded.unit(loaded.from_native(raw)).requires_grad_(True)
    (grad,) = torch.autograd.grad(loaded.logits(x).max(dim=1).values.sum(), x)
    assert bool(torch.isfinite(grad).all()) and bool((grad != 0).any())  # attacks differentiate through it
