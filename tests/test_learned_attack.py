"""The learned adversary (`runtime.attacks.learned`, `runtime.learn.attacker`): the directed PGD moves a
hand-built victim where it is told, and a director trained at a smoke budget learns where to push it,
lowering its return."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.vector import VectorEnv

from runtime.attacks import LEARNED, PROTOCOLS, DirectedPGD, make_attack
from runtime.learn.attacker import AttackerEnv, train_attacker
from runtime.learn.ppo import PPOConfig
from runtime.study.episodes import run_episodes

EPISODE = 8


class Sides(VectorEnv):
    """Each step one of two states, one-hot, drawn at random; the right action is the state's index
    (reward 1, else 0); episodes of `EPISODE` steps. With ``autoreset=False`` ended episodes stay done."""

    def __init__(self, num_envs: int, rng: np.random.Generator | int, autoreset: bool = True) -> None:
        self.num_envs, self.rng, self.autoreset = num_envs, np.random.default_rng(rng), autoreset
        self.single_observation_space = spaces.Box(0, 1, (2,), np.float32)
        self.single_action_space = spaces.Discrete(2)
        self.observation_space = spaces.Box(0, 1, (num_envs, 2), np.float32)
        self.action_space = spaces.MultiDiscrete([2] * num_envs)
        self.t = np.zeros(num_envs, np.int64)
        self.done = np.zeros(num_envs, bool)

    def _draw(self) -> np.ndarray:
        self.state = self.rng.integers(2, size=self.num_envs)
        return np.eye(2, dtype=np.float32)[self.state]

    def reset(self, *, seed=None, options=None):
        self.t[:], self.done[:] = 0, False
        return self._draw(), {}

    def step(self, actions):
        reward = ((np.asarray(actions) == self.state) & ~self.done).astype(np.float64)
        self.t += 1
        ended = self.t >= EPISODE
        if self.autoreset:
            self.t[ended] = 0
        else:
            self.done |= ended
        return self._draw(), reward, np.zeros(self.num_envs, bool), ended, {}


class Victim(torch.nn.Module):
    """Right in every state, by a margin an eps of 0.6 can overturn: logits ``5 (x_0 - x_1)`` for action 0."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = 5 * (x[:, 0] - x[:, 1])
        return torch.stack([d, -d], dim=1)


class Greedy:
    def __init__(self, net: torch.nn.Module) -> None:
        self.net = net

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).argmax(dim=1)


EPS = 0.6
DIRECTOR = PPOConfig(total_steps=2_048, num_envs=8, num_steps=16, num_minibatches=2, lr=1e-3, clip_coef=0.2,
                     episodic_life=False, clip_rewards=False, arch="mlp", hidden=(16,), seed=0)


def test_directed_pgd_pulls_towards_a_target_or_pushes_off_the_victims_action():
    victim, x = Victim(), torch.eye(2).repeat(4, 1)  # states 0, 1, 0, 1, ...
    pgd = DirectedPGD(EPS, alpha=EPS / 4, steps=10, generator=torch.Generator().manual_seed(0))
    towards = torch.tensor([1, 0, 0, 1] * 2)  # the wrong action, then the victim's own
    out = pgd(victim, x, towards)
    assert torch.equal(victim(out).argmax(dim=1), towards)
    away = pgd(victim, x, torch.full((8,), 2))  # direction |A|: off the clean action, as PGD
    assert torch.equal(victim(away).argmax(dim=1), 1 - x.argmax(dim=1))
    for y in (out, away):
        assert float((y - x).abs().max()) <= EPS + 1e-6 and float(y.min()) >= 0 and float(y.max()) <= 1
    with pytest.raises(ValueError, match="direction"):
        pgd(victim, x)


def test_the_attackers_env_rewards_the_victims_loss():
    victim = Victim()
    env = AttackerEnv(Sides(4, 0), Greedy(victim), victim, DirectedPGD(EPS, generator=torch.Generator().manual_seed(0)))
    assert env.single_action_space.n == 3  # two target actions and the push off the victim's own
    obs, _ = env.reset()
    wrong = 1 - obs.argmax(axis=1)
    _, reward, *_ = env.step(wrong)
    assert np.array_equal(reward, np.full(4, -0.0))  # the victim was moved off the right action: it scored 0
    obs = env._obs
    _, reward, *_ = env.step(obs.argmax(axis=1))  # pulled towards its own action: it scores, the attacker pays
    assert np.array_equal(reward, np.full(4, -1.0))


@pytest.mark.slow  # a learning run: 2,048 attacker steps, about 10 s
def test_a_director_trained_at_a_smoke_budget_lowers_the_victims_return():
    victim = Victim()
    director, info = train_attacker(lambda n, rng: Sides(n, rng), Greedy(victim), victim, EPS, PROTOCOLS["paper"],
                                    DIRECTOR)
    assert info["global_step"] == DIRECTOR.total_steps and info["spec"]["n_actions"] == 3
    with torch.no_grad():
        chosen = director(torch.eye(2)).argmax(dim=1)
    assert chosen.tolist() in ([1, 0], [2, 2], [1, 2], [2, 0])  # never the victim's own action
    attack = make_attack(LEARNED, EPS, torch.Generator().manual_seed(1), PROTOCOLS["paper"], director)

    def mean_return(attacked: bool) -> float:
        stats = run_episodes(Greedy(victim), Sides(50, 7, autoreset=False), lambda info, t: np.zeros(50, bool),
                             (lambda x: attack(victim, x)) if attacked else None)
        return stats.mean

    assert mean_return(False) == EPISODE
    assert mean_return(True) <= 0.1 * EPISODE


def test_a_learned_attack_needs_its_director():
    with pytest.raises(ValueError, match="director"):
        make_attack(LEARNED, 0.1, torch.Generator())
