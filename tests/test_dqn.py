"""The DQN learner: better than random at the smoke budget, and deterministic for a seed."""

import pytest
import torch

from runtime.envs.goalgrid import MAIN_REWARD, GoalGridAdapter, GoalGridBatch
from runtime.errors import ResumeFileError
from runtime.study.episodes import RandomDecider, run_episodes
from runtime.learn.dqn import DQNConfig, train_dqn
from runtime.fusion.methods import PolicyMethod


def MAKE(n, rng):  # noqa: N802  (the training env factory of the main task)
    return GoalGridBatch(n, MAIN_REWARD, seed=rng)


def _episodes(decider, n: int = 300, seed: int = 11):
    env = GoalGridBatch(n, MAIN_REWARD, seed=seed, autoreset=False)
    return run_episodes(decider, env, GoalGridAdapter({"size": 7, "max_steps": 30}).success)


@pytest.mark.slow
def test_smoke_dqn_beats_a_random_policy():
    torch.set_num_threads(1)
    net, info = train_dqn(MAKE, DQNConfig.smoke())
    learned, random = _episodes(PolicyMethod("dqn", net)), _episodes(RandomDecider(4, seed=11))
    assert learned.mean > random.mean + 3, (learned.mean, random.mean)
    assert learned.success.mean() > 0.25 and info["spec"]["arch"] == "mlp"


def test_same_seed_same_weights():
    config = DQNConfig.smoke(total_steps=1_600, learning_starts=400)
    a, _ = train_dqn(MAKE, config)
    b, _ = train_dqn(MAKE, config)
    c, _ = train_dqn(MAKE, DQNConfig.smoke(total_steps=1_600, learning_starts=400, seed=1))
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values()))


def test_replay_buffer_stores_each_frame_once_and_pairs_it_with_its_true_successor():
    """Every sampled transition is one that was added: its s' is the next step's observation of the same
    env, or the final observation of a truncated episode; the ring holds one copy of each frame and
    forgets the oldest rows (with their final observations) once full."""
    import numpy as np
    from gymnasium import spaces

    from runtime.learn.dqn import ReplayBuffer

    rng = np.random.default_rng(0)
    n, rows = 3, 5
    space = spaces.Box(-np.inf, np.inf, (1,), np.float32)  # each observation is its own id: 10 * step + env
    buffer = ReplayBuffer.allocate(rows * n, n, space)
    assert buffer.obs.shape == (rows, n, 1) and not hasattr(buffer, "next_obs")
    truth: dict[float, tuple[float, float, bool]] = {}  # obs id -> (action, true next id, terminated)
    ids = np.arange(n, dtype=np.float32)
    for step in range(40):
        terminated, truncated = rng.random(n) < 0.2, rng.random(n) < 0.2
        final = -(10 * step + np.arange(n, dtype=np.float32)) - 1  # distinct ids for final observations
        nxt = 10 * (step + 1) + np.arange(n, dtype=np.float32)
        actions = rng.integers(0, 4, n)
        buffer.add(ids[:, None], actions, actions.astype(np.float32), terminated, truncated, final[:, None])
        for j in range(n):
            ended = terminated[j] or truncated[j]
            truth[float(ids[j])] = (float(actions[j]), float(final[j] if ended else nxt[j]), bool(terminated[j]))
        ids = nxt
        assert len(buffer) == (min(step + 1, rows) - 1) * n
        assert len(buffer.finals) <= rows * n
        if len(buffer) == 0:
            continue
        obs, next_obs, a, r, term = buffer.sample(64, rng, "cpu")
        for o, o2, ai, ti in zip(obs[:, 0].tolist(), next_obs[:, 0].tolist(), a.tolist(), term.tolist()):
            action, true_next, was_terminated = truth[o]
            assert o >= 10 * (step + 1 - rows)  # only the last `rows` steps survive
            assert ai == action and ti == float(was_terminated)
            if not was_terminated:  # a terminated transition's s' is never read
                assert o2 == true_next


class Interrupted(Exception):
    """The kill a resume test simulates."""


@pytest.mark.slow
def test_resume_is_exact_with_an_adversary_and_a_demonstration_loss(tmp_path):
    """A run killed after its resume file was written goes on from it and ends with the weights, curve,
    adversary counts and episode totals of an uninterrupted run: every generator (exploration, replay
    sampling, env, adversary, demonstration minibatches) and the replay buffer come back."""
    import numpy as np

    from runtime.learn.adversarial import AdversarialConfig, UnionAdversary
    from runtime.learn.bc import BCConfig, DemonstrationLoss, Demonstrations

    torch.set_num_threads(1)
    config = DQNConfig.smoke(total_steps=800, num_envs=8, buffer_size=1_000, learning_starts=200)
    space = MAKE(1, np.random.default_rng(0)).single_observation_space
    rng = np.random.default_rng(5)
    demos = Demonstrations(space=space, obs=rng.integers(0, 2, (64, *space.shape)).astype(space.dtype),
                           actions=rng.integers(0, 4, 64), taken=rng.integers(0, 4, 64), episodes=1, successes=0,
                           mean_length=64.0)

    def run(**kwargs):
        adversary = UnionAdversary(AdversarialConfig(eps=0.05, seed=3))
        demo_loss = DemonstrationLoss(demos, BCConfig(batch_size=16), seed=1, weight=0.5)
        net, info = train_dqn(MAKE, config, adversary=adversary, extra_loss=demo_loss, log_rows=10, **kwargs)
        return net, info, adversary

    full: list[tuple[int, dict]] = []
    straight, info, straight_adversary = run(log=lambda step, m: full.append((step, m)))
    path = tmp_path / "dqn.resume"

    def crash(step: int, metrics: dict) -> None:
        if step == 50 * config.num_envs:  # logged before the save at iteration 50: the file is from 25
            raise Interrupted

    with pytest.raises(Interrupted):
        run(log=crash, checkpoint=path, checkpoint_every=25)
    assert path.exists()
    rows: list[tuple[int, dict]] = []
    resumed, resumed_info, resumed_adversary = run(log=lambda step, m: rows.append((step, m)), checkpoint=path,
                                                   checkpoint_every=25)
    assert resumed_info["resumed_from"] == 25 and info["resumed_from"] == 0
    assert all(torch.equal(x, y) for x, y in zip(straight.state_dict().values(), resumed.state_dict().values()))
    assert [s for s, _ in rows] == [s for s, _ in full] == [k * 10 * config.num_envs for k in range(1, 11)]
    drop_speed = lambda rs: np.array([[v for k, v in m.items() if k != "charts/SPS"] for _, m in rs])  # noqa: E731
    assert np.array_equal(drop_speed(rows), drop_speed(full), equal_nan=True)
    assert resumed_adversary.counts == straight_adversary.counts and sum(straight_adversary.counts.values()) > 0
    assert (resumed_info["episodes"], resumed_info["updates"]) == (info["episodes"], info["updates"])
    with pytest.raises(ValueError, match="another DQN config"):
        train_dqn(MAKE, DQNConfig.smoke(**{**config.__dict__, "lr": config.lr / 2}), checkpoint=path)
    with pytest.raises(ResumeFileError, match="whose adversary differs"):
        train_dqn(MAKE, config, extra_loss=DemonstrationLoss(demos, BCConfig(batch_size=16), seed=1), checkpoint=path)
