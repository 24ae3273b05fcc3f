"""PPO: GAE and the clipped losses against hand computations, CleanRL's initialisation, learning on a
small gridworld, exact resume from a checkpoint, adversarial training inside the eps ball."""

import math

import numpy as np
import gymnasium
import pytest
import torch

from runtime.attacks import AttackSettings
from runtime.envs import storage_high, to_unit_float
from runtime.errors import ResumeFileError
from runtime.envs.goalgrid import MAIN_REWARD, GoalGridAdapter, GoalGridBatch
from runtime.study.episodes import RandomDecider, run_episodes
from runtime.learn.adversarial import AdversarialConfig, UnionAdversary
from runtime.learn.ppo import ActorCritic, PPOConfig, gae, learning_dones, minibatch_obs, policy_loss, train_ppo, value_loss
from runtime.policy.checkpoint import build_network

SIZE = 5
"""The learning test's grid: 5 x 5 (fewer states than the study's 7 x 7, so a few seconds of PPO learn it)."""


def MAKE(n, rng):  # noqa: N802  (the training env factory of the main task)
    return GoalGridBatch(n, MAIN_REWARD, size=SIZE, seed=rng)


GRID = PPOConfig.smoke(arch="mlp", num_envs=8, num_steps=16, total_steps=8 * 8 * 16, clip_rewards=False)
"""8 updates of 128 agent steps on the gridworld: the determinism, resume and adversarial tests."""


def _params(net: torch.nn.Module) -> list[torch.Tensor]:
    return list(net.state_dict().values())


def test_gae_by_hand():
    """gamma = lambda = 0.5. Env 0 loses a life at step 1 (no bootstrap across it), env 1 is truncated
    at the last step (its next value, 10, is not used)."""
    rewards = torch.tensor([[1.0, 0.0], [0.0, 0.0], [2.0, 0.0], [1.0, -1.0]])
    values = torch.tensor([[0.5, 1.0], [1.0, 1.0], [0.0, 1.0], [2.0, 1.0]])
    info = {"life_lost": np.array([True, False])}
    step1 = learning_dones(np.array([False, False]), np.array([False, False]), info, episodic_life=True)
    step3 = learning_dones(np.array([False, False]), np.array([False, True]), {}, episodic_life=True)
    assert step1.tolist() == [True, False] and step3.tolist() == [False, True]
    assert not learning_dones(np.array([False, False]), np.array([False, False]), info, episodic_life=False).any()
    none = np.zeros(2, bool)
    dones = torch.tensor(np.stack([none, step1, none, step3]), dtype=torch.float32)
    advantages, returns = gae(rewards, values, dones, torch.tensor([4.0, 10.0]), gamma=0.5, gae_lambda=0.5)
    # env 0: A3 = 1 + .5*4 - 2 = 1; A2 = (2 + .5*2 - 0) + .25*1 = 3.25; A1 = 0 - 1 = -1 (done);
    #        A0 = (1 + .5*1 - .5) + .25*(-1) = .75
    # env 1: A3 = -1 - 1 = -2; A2 = (.5 - 1) + .25*(-2) = -1; A1 = -.5 - .25 = -.75; A0 = -.5 - .1875
    expected = torch.tensor([[0.75, -0.6875], [-1.0, -0.75], [3.25, -1.0], [1.0, -2.0]])
    assert torch.allclose(advantages, expected) and torch.allclose(returns, expected + values)


def test_clipped_losses_by_hand():
    old = torch.log(torch.tensor([0.5, 0.5, 0.5]))
    new = torch.log(torch.tensor([0.6, 0.4, 0.5]))  # ratios 1.2, 0.8, 1.0
    loss, logratio = policy_loss(new, old, torch.tensor([1.0, 1.0, -2.0]), clip_coef=0.1)
    # max(-A r, -A clip(r)): max(-1.2, -1.1) = -1.1; max(-0.8, -0.9) = -0.8; max(2, 2) = 2
    assert math.isclose(float(loss), (-1.1 - 0.8 + 2.0) / 3, rel_tol=1e-5)
    assert torch.allclose(logratio.exp(), torch.tensor([1.2, 0.8, 1.0]))
    new_v, old_v, ret = torch.tensor([1.0, 0.0]), torch.tensor([0.5, 0.5]), torch.tensor([2.0, 0.4])
    # unclipped (1, 0.16); clipped values (0.6, 0.4) -> (1.96, 0); the max: (1.96, 0.16)
    assert math.isclose(float(value_loss(new_v, old_v, ret, 0.1, clip_vloss=True)), 0.5 * (1.96 + 0.16) / 2, rel_tol=1e-5)
    assert math.isclose(float(value_loss(new_v, old_v, ret, 0.1, clip_vloss=False)), 0.5 * (1.0 + 0.16) / 2, rel_tol=1e-5)


def test_orthogonal_init_and_the_shared_trunk():
    spec = PPOConfig().network_spec((4, 84, 84), 18)
    actor = build_network(spec)
    agent = ActorCritic(actor)
    agent.orthogonal_init()
    assert agent.trunk[0] is actor[0] and agent.head is actor[-1]
    assert {id(p) for p in actor.parameters()} <= {id(p) for p in agent.parameters()}
    assert sum(p.numel() for p in agent.parameters()) == sum(p.numel() for p in actor.parameters()) + 513
    layers = [m for m in agent.trunk.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    assert len(layers) == 4  # conv 8x8, conv 4x4, conv 3x3, Linear 512
    for layer, gain in [*((m, 2**0.5) for m in layers), (agent.head, 0.01), (agent.critic, 1.0)]:
        w = layer.weight.detach().flatten(1)  # (out, in * k * k): rows orthogonal, each of norm `gain`
        assert torch.allclose(w @ w.T, gain**2 * torch.eye(len(w)), atol=1e-4 * max(1.0, gain**2))
        assert not layer.bias.any()


def test_minibatch_obs_is_the_stored_rows_divided_once():
    """The learner's minibatch input: the rows of the uint8 rollout, divided by 255 exactly as
    `to_unit_float` does (bit for bit), in channels-last layout for a conv net; vectors pass as rows."""
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(64, 4, 12, 12), dtype=np.uint8)
    space = gymnasium.spaces.Box(0, 255, shape=frames.shape[1:], dtype=np.uint8)
    idx = rng.permutation(64)[:16]
    x = minibatch_obs(torch.from_numpy(frames), torch.from_numpy(idx), storage_high(space), True, "cpu")
    assert x.dtype == torch.float32 and x.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(x, to_unit_float(frames[idx], space))
    vectors = rng.normal(size=(10, 3)).astype(np.float32)
    v = minibatch_obs(torch.from_numpy(vectors), torch.tensor([3, 1]), None, True, "cpu")
    assert torch.equal(v, torch.from_numpy(vectors[[3, 1]]))


class SampledPolicy:
    """Acts by sampling the actor's softmax (the stochastic policy PPO trains), from a seeded generator."""

    def __init__(self, net: torch.nn.Module, seed: int) -> None:
        self.net, self.generator = net, torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.multinomial(self.net(obs).softmax(-1), 1, generator=self.generator).squeeze(1)


def test_ppo_learns_the_small_gridworld():
    """~3 s: 32 updates of 64 x 32 steps. The random policy's mean return on this grid is about -17
    (1000 episodes); the trained stochastic policy measured -9.7 to -6.5 over seeds 0-7."""
    torch.set_num_threads(1)
    config = PPOConfig(arch="mlp", num_envs=64, num_steps=32, total_steps=65_536, lr=1e-3, num_minibatches=8,
                       clip_rewards=False)
    net, info = train_ppo(MAKE, config)

    def episodes(decider):
        env = GoalGridBatch(1000, MAIN_REWARD, size=SIZE, seed=11, autoreset=False)
        return run_episodes(decider, env, GoalGridAdapter({"size": SIZE, "max_steps": 30}).success)

    learned, random = episodes(SampledPolicy(net, seed=11)), episodes(RandomDecider(4, seed=11))
    assert learned.mean > random.mean + 5, (learned.mean, random.mean)
    assert info["updates"] == 32 and info["spec"]["arch"] == "mlp" and info["episodes"] > 1000


def test_same_seed_same_weights():
    torch.set_num_threads(1)
    a, _ = train_ppo(MAKE, GRID)
    b, _ = train_ppo(MAKE, GRID)
    c, _ = train_ppo(MAKE, PPOConfig.smoke(**{**GRID.__dict__, "seed": 1}))
    assert all(torch.equal(x, y) for x, y in zip(_params(a), _params(b)))
    assert not all(torch.equal(x, y) for x, y in zip(_params(a), _params(c)))


class Interrupted(Exception):
    pass


def test_resume_is_exact(tmp_path):
    """8 updates straight == 4 updates, a crash right after the checkpoint, then a resumed run."""
    torch.set_num_threads(1)
    config = PPOConfig.smoke(**{**GRID.__dict__, "checkpoint_every": 2})
    straight, info = train_ppo(MAKE, config)
    path = tmp_path / "ppo.resume"
    rows: list[dict] = []

    def crash_at_half(step: int, metrics: dict) -> None:
        rows.append(metrics)
        if step == 4 * config.batch_size:
            raise Interrupted

    with pytest.raises(Interrupted):
        train_ppo(MAKE, config, log=crash_at_half, log_rows=8, checkpoint=path)
    assert path.exists() and len(rows) == 4
    assert "charts/episodic_return" in rows[-1] and "losses/explained_variance" in rows[-1]
    full: list[tuple[int, dict]] = []
    train_ppo(MAKE, config, log=lambda step, m: full.append((step, m)), log_rows=8)
    resumed_rows: list[tuple[int, dict]] = []
    resumed, resumed_info = train_ppo(MAKE, config, checkpoint=path, log=lambda step, m: resumed_rows.append((step, m)),
                                      log_rows=8)
    assert resumed_info["resumed_from"] == 4
    # the resumed curve is whole: the rows before the kill, then the rest, as an uninterrupted run's
    assert [step for step, _ in resumed_rows] == [step for step, _ in full] == [k * config.batch_size for k in range(1, 9)]
    without_speed = lambda rows: [{k: v for k, v in m.items() if k != "charts/SPS"} for _, m in rows]  # noqa: E731
    assert np.array_equal(as_array(without_speed(resumed_rows)), as_array(without_speed(full)), equal_nan=True)
    assert all(torch.equal(x, y) for x, y in zip(_params(straight), _params(resumed)))
    assert resumed_info["episodes"] == info["episodes"] and resumed_info["train_return"] == info["train_return"]
    with pytest.raises(ResumeFileError, match="another PPO config"):
        train_ppo(MAKE, PPOConfig.smoke(**{**config.__dict__, "lr": 1e-3}), checkpoint=path)


def test_stages_of_one_run(tmp_path):
    """``until`` takes the policy part-way (3 of 8 updates, off the checkpoint period) and a later call
    goes on: the stages end where an uninterrupted run ends, and a resume file past ``until`` is refused."""
    torch.set_num_threads(1)
    config = PPOConfig.smoke(**{**GRID.__dict__, "checkpoint_every": 2})
    straight, _ = train_ppo(MAKE, config)
    path = tmp_path / "ppo.resume"
    early, info = train_ppo(MAKE, config, checkpoint=path, until=3 * config.batch_size + 5)
    assert info["updates"] == 3 and info["global_step"] == 3 * config.batch_size
    assert not all(torch.equal(x, y) for x, y in zip(_params(straight), _params(early)))
    again, _ = train_ppo(MAKE, config, checkpoint=path, until=3 * config.batch_size)  # nothing left: the same actor
    assert all(torch.equal(x, y) for x, y in zip(_params(early), _params(again)))
    final, info = train_ppo(MAKE, config, checkpoint=path)
    assert info["resumed_from"] == 3 and info["updates"] == 8
    assert all(torch.equal(x, y) for x, y in zip(_params(straight), _params(final)))
    with pytest.raises(ValueError, match="past until"):
        train_ppo(MAKE, config, checkpoint=path, until=config.batch_size)
    with pytest.raises(ValueError, match="needs a checkpoint"):
        train_ppo(MAKE, config, until=config.batch_size)

def as_array(rows: list[dict]) -> np.ndarray:
    """Metric rows as a (rows, names) array, names in the first row's order."""
    return np.array([[row[k] for k in rows[0]] for row in rows], dtype=np.float64)


class Recording:
    """A `UnionAdversary` that checks every perturbation it returns against the eps ball and [0, 1]."""

    def __init__(self, adversary: UnionAdversary) -> None:
        self.adversary, self.calls, self.max_delta = adversary, 0, 0.0
        self.clean_weight = adversary.clean_weight

    def __call__(self, model, obs):
        adv = self.adversary(model, obs)
        assert adv.shape == obs.shape and adv.dtype == torch.float32
        assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0
        self.calls += 1
        self.max_delta = max(self.max_delta, float((adv - obs).abs().max()))
        return adv


def test_adversarial_ppo_stays_in_the_eps_ball():
    torch.set_num_threads(1)
    eps = 0.1
    adversary = Recording(UnionAdversary(AdversarialConfig(eps=eps, settings=AttackSettings(2, 2, 10))))
    adv_net, _ = train_ppo(MAKE, GRID, adversary=adversary)
    clean_net, _ = train_ppo(MAKE, GRID)
    assert adversary.calls == GRID.num_updates * GRID.num_minibatches  # one chunk per minibatch of each rollout
    assert 0.0 < adversary.max_delta <= eps + 1e-6
    assert sum(adversary.adversary.counts.values()) == adversary.calls
    assert not all(torch.equal(x, y) for x, y in zip(_params(adv_net), _params(clean_net)))


def test_adversarial_resume_keeps_the_attack_counts(tmp_path):
    """An adversarial run killed after its checkpoint and resumed reports the attack counts of the whole
    run, and ends with the uninterrupted run's weights."""
    torch.set_num_threads(1)
    config = PPOConfig.smoke(**{**GRID.__dict__, "checkpoint_every": 2})
    adversary = lambda: UnionAdversary(AdversarialConfig(eps=0.1, settings=AttackSettings(2, 2, 10)))  # noqa: E731
    straight_adversary = adversary()
    straight, _ = train_ppo(MAKE, config, adversary=straight_adversary)
    path = tmp_path / "ppo.resume"

    def crash_at_half(step: int, metrics: dict) -> None:
        if step == 4 * config.batch_size:
            raise Interrupted

    with pytest.raises(Interrupted):
        train_ppo(MAKE, config, log=crash_at_half, log_rows=8, checkpoint=path, adversary=adversary())
    resumed_adversary = adversary()
    resumed, _ = train_ppo(MAKE, config, checkpoint=path, adversary=resumed_adversary)
    assert resumed_adversary.counts == straight_adversary.counts
    assert sum(straight_adversary.counts.values()) == config.num_updates * config.num_minibatches
    assert all(torch.equal(x, y) for x, y in zip(_params(straight), _params(resumed)))
