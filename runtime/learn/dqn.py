"""DQN (Mnih et al., 2015) on any batched env of the study, in the style of CleanRL's ``dqn.py``.

One file, top to bottom: the config, the replay buffer, the training loop.

Per step, each of ``num_envs`` parallel episodes acts epsilon-greedily on ``Q(s, .)`` with epsilon
decaying linearly from ``start_e`` to ``end_e`` over the first ``exploration_fraction`` of training.
Transitions ``(s, a, r, s', terminated)`` go into a ring buffer. Every ``train_frequency`` vector
steps (after ``learning_starts`` env steps) we take ``gradient_steps`` Adam steps on the TD loss over
uniform minibatches::

    y      = r + gamma * (1 - terminated) * max_a' Q_target(s', a')
    loss   = mean( (Q(s, a) - y)^2 )          (or the Huber loss, loss="huber")

and copy ``Q`` into ``Q_target`` every ``target_update_interval`` gradient steps. A truncated episode
(the step limit) is not terminal: its target bootstraps from the last observation of that episode.

The Q-network is `runtime.policy.checkpoint.build_network` of an ``"mlp"`` spec (``arch="grid_cnn"`` is the
alternative); its Q-values are the policy's logits, i.e. the action distribution used downstream (fusion, attacks) is ``softmax(Q(s, .))``.

The env comes from a factory (``make_env(num_envs, rng)``, a gymnasium `VectorEnv` with same-step
autoreset); the replay buffer stores observations in the env's own dtype (uint8 planes or frames stay
uint8, float observations stay float) and `runtime.envs.to_unit_float` scales them at the network.
Training curves are reported under CleanRL's metric names (``charts/episodic_return``,
``losses/td_loss``, ``losses/q_values``, ``charts/epsilon``, ``charts/SPS``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Literal

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from runtime.envs import to_unit_float
from runtime.errors import ResumeFileError
from runtime.learn.common import Adversary, Log, MakeEnv, ResumeFile, has_state, replay
from runtime.policy.checkpoint import build_network


@dataclass(frozen=True)
class DQNConfig:
    """Every DQN hyper-parameter. The defaults are the ``cpu`` preset."""

    total_steps: int = 1_200_000
    """environment steps, all parallel envs together"""
    num_envs: int = 256
    lr: float = 1e-3
    gamma: float = 0.9
    buffer_size: int = 100_000
    batch_size: int = 128
    learning_starts: int = 2_000
    """environment steps of pure exploration before the first gradient step"""
    train_frequency: int = 1
    """vector steps (each ``num_envs`` env steps) between training rounds"""
    gradient_steps: int = 2
    """gradient steps per training round"""
    target_update_interval: int = 250
    """gradient steps between copies of the online network into the target network"""
    start_e: float = 1.0
    end_e: float = 0.05
    exploration_fraction: float = 0.3
    """fraction of ``total_steps`` over which epsilon decays from ``start_e`` to ``end_e``"""
    arch: Literal["mlp", "grid_cnn", "nature_cnn"] = "mlp"
    """the Q-network (`runtime.policy.checkpoint.build_network`): an MLP on the flattened planes, 3x3
    convolutions (``channels``) over them followed by the ``hidden`` layers, or the Nature CNN for
    image observations (convs 32-64-64, linear 512; ``hidden`` unused)"""
    channels: tuple[int, ...] = (16, 16)
    """grid_cnn only"""
    hidden: tuple[int, ...] = (128, 128)
    loss: Literal["huber", "mse"] = "mse"
    max_grad_norm: float = 10.0
    seed: int = 0

    def network_spec(self, obs_shape: tuple[int, ...], n_actions: int) -> dict[str, Any]:
        """The Q-network's spec for `runtime.policy.checkpoint.build_network`."""
        spec: dict[str, Any] = {"arch": self.arch, "in_shape": list(obs_shape), "hidden": list(self.hidden),
                                "n_actions": n_actions}
        if self.arch == "grid_cnn":
            spec["channels"] = list(self.channels)
        return spec

    @classmethod
    def cpu(cls, **overrides: Any) -> DQNConfig:
        """Near-optimal on the gridworld main task (optimal mean return over the same 1000 layouts:
        5.24): measured greedy return 4.87, success 98.5% over 1000 episodes (random policy: -22.2),
        9.4k gradient steps, 25 s on one CPU thread on a lightly shared 2-core machine. Large batches
        of fresh experience per gradient step matter most for the MLP (tuning notes: 12.5k updates on
        400k steps gave ~4.5, on 800k-1.2M steps ~4.8-4.9)."""
        return cls(**overrides)

    @classmethod
    def smoke(cls, **overrides: Any) -> DQNConfig:
        """About 10 s on one thread (5k gradient steps): greedy return ~+0.9, success ~85% (two seeds,
        1000 episodes) against the random policy's -22.2. Below ~4k gradient steps the MLP's greedy
        policy is still no better than random."""
        base = cls(total_steps=160_000, num_envs=64, buffer_size=50_000, learning_starts=1_000, exploration_fraction=0.2)
        return replace(base, **overrides)


@dataclass
class ReplayBuffer:
    """A ring of ``rows`` vector steps of ``n`` envs, each observation stored once, in its space's dtype
    (uint8 frames stay uint8, so storage is exact): obs (rows, n, *obs_shape); actions (rows, n);
    rewards, terminated, truncated (rows, n).

    The next observation of transition (k, j) is the next row's obs[k + 1, j] (same-step autoreset
    writes each env's next state there) unless env j's episode ended at step k: a terminated
    transition needs none (its target does not bootstrap), a truncated one keeps its last observation
    (``info["final_obs"]``) in `finals`, keyed by (k, j) and dropped when row k is overwritten. So a
    DQN on 3x128x128 frames holds one copy of each frame, not two; the newest row waits one step until
    its successor is written before it is sampled."""

    space: spaces.Box
    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    finals: dict[tuple[int, int], np.ndarray]
    pos: int = 0
    """The row the next `add` writes."""
    written: int = 0
    """Rows written so far (capped at the ring's size)."""

    @classmethod
    def allocate(cls, size: int, num_envs: int, space: spaces.Box) -> ReplayBuffer:
        """Room for ``size`` transitions: ``max(2, size // num_envs)`` rows of ``num_envs``."""
        rows = max(2, size // num_envs)
        return cls(space=space, obs=np.zeros((rows, num_envs, *space.shape), space.dtype),
                   actions=np.zeros((rows, num_envs), np.int64), rewards=np.zeros((rows, num_envs), np.float32),
                   terminated=np.zeros((rows, num_envs), bool), truncated=np.zeros((rows, num_envs), bool), finals={})

    def add(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminated: np.ndarray,
            truncated: np.ndarray, final_obs: np.ndarray) -> None:
        """One vector step: obs (n, *obs_shape) the states acted in, actions, rewards, terminated,
        truncated (n,), final_obs (n, *obs_shape) the true next states (read for truncated envs only)."""
        k, n = self.pos, self.obs.shape[1]
        for j in range(n):
            self.finals.pop((k, j), None)
        self.obs[k], self.actions[k], self.rewards[k] = obs, actions, rewards
        self.terminated[k], self.truncated[k] = terminated, truncated
        for j in np.flatnonzero(truncated & ~terminated):
            self.finals[(k, int(j))] = final_obs[j].copy()
        self.pos = (k + 1) % len(self.obs)
        self.written = min(self.written + 1, len(self.obs))

    def get_state(self) -> dict[str, Any]:
        """Every stored transition and the ring's position, for a learner's resume file."""
        return {"obs": self.obs, "actions": self.actions, "rewards": self.rewards, "terminated": self.terminated,
                "truncated": self.truncated, "finals": [[k, j, o] for (k, j), o in self.finals.items()],
                "pos": self.pos, "written": self.written}

    def set_state(self, state: dict[str, Any]) -> None:
        for name in ("obs", "actions", "rewards", "terminated", "truncated"):
            getattr(self, name)[...] = state[name]
        self.finals = {(int(k), int(j)): o for k, j, o in state["finals"]}
        self.pos, self.written = int(state["pos"]), int(state["written"])

    def __len__(self) -> int:
        """Transitions that can be sampled (every written row but the newest)."""
        return max(self.written - 1, 0) * self.obs.shape[1]

    def sample(self, batch_size: int, rng: np.random.Generator, device: str) -> tuple[torch.Tensor, ...]:
        """A uniform minibatch over `len(self)` transitions: obs, next_obs (B, *obs_shape) float32 in
        [0, 1]; actions (B,) int64; rewards, terminated (B,) float32."""
        rows, n = len(self.obs), self.obs.shape[1]
        flat = rng.integers(len(self), size=batch_size)
        k = (self.pos - self.written + flat // n) % rows  # the oldest sampleable row first
        j = flat % n
        next_obs = self.obs[(k + 1) % rows, j]
        for i in np.flatnonzero(self.truncated[k, j] & ~self.terminated[k, j]):
            next_obs[i] = self.finals[(int(k[i]), int(j[i]))]
        return (
            to_unit_float(self.obs[k, j], self.space, device),
            to_unit_float(next_obs, self.space, device),
            torch.from_numpy(self.actions[k, j]).to(device),
            torch.from_numpy(self.rewards[k, j]).to(device),
            torch.from_numpy(self.terminated[k, j].astype(np.float32)).to(device),
        )


def linear_schedule(start_e: float, end_e: float, duration: float, t: int) -> float:
    slope = (end_e - start_e) / duration
    return max(slope * t + start_e, end_e)


def train_dqn(
    make_env: MakeEnv,
    config: DQNConfig = DQNConfig(),
    device: str = "cpu",
    log: Log | None = None,
    adversary: Adversary | None = None,
    log_rows: int = 100,
    init: nn.Module | None = None,
    extra_loss: Callable[[nn.Module, nn.Module], torch.Tensor] | None = None,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int | None = None,
) -> tuple[nn.Module, dict[str, Any]]:
    """Train a Q-network on the episodes of ``make_env``; with ``init`` (a network of this config's
    spec, e.g. `runtime.learn.bc.pretrain`'s), start from a copy of its weights instead of a fresh
    initialisation (the refinement of a cloned policy); ``extra_loss(q_network, target_network)`` is
    added to every gradient step's loss (`runtime.learn.bc.DemonstrationLoss`: DQfD's supervised term in fine-tuning).

    With an ``adversary`` (adversarial training), every minibatch's TD loss is
    ``w * TD(Q(s, a), y) + (1 - w) * TD(Q(adversary(Q, s), a), y)`` with ``w = adversary.clean_weight``
    and the same clean target ``y``.

    Deterministic for a given ``config.seed`` (and torch thread count): the environment, exploration
    and replay sampling draw from their own numpy generators spawned from the seed, and the network is
    initialised under a forked, locally seeded torch RNG. ``log`` receives about ``log_rows`` rows of
    training metrics (CleanRL's names, see the module docstring); it reads, never changes, the run.

    With ``checkpoint``, every ``checkpoint_every`` vector steps (default: a tenth of the run) a resume
    file (`runtime.learn.common.ResumeFile`) is written atomically: both networks, the optimizer, the
    generators, the replay buffer, the env's ``get_state()`` where it has one, the adversary's and
    ``extra_loss``'s state where they have one, and the loop's variables. If the file exists the run
    goes on from it (a `ResumeFileError` if it was written for another config) and ends exactly as an
    uninterrupted run would; the resumed run first hands ``log`` the rows logged before. The interval
    is an argument, not part of the config, so it changes no result and no cache key.

    Returns the online network (eval mode, on ``device``) and an info dict: ``spec`` (the network spec
    for `runtime.policy.checkpoint.save_checkpoint`), ``episodes`` (training episodes finished),
    ``train_return`` (mean return of the last 100 of them), ``updates`` (gradient steps), ``loss``
    (last TD loss), ``resumed_from`` (the vector step a resume file started at, else 0) and ``seconds``
    (wall time, the calls before a resume included).
    """
    start_time = time.perf_counter()
    env_seed, explore_seed, replay_seed = np.random.SeedSequence(config.seed).spawn(3)
    env = make_env(config.num_envs, np.random.default_rng(env_seed))
    space, n_actions = env.single_observation_space, int(env.single_action_space.n)
    explore_rng, replay_rng = np.random.default_rng(explore_seed), np.random.default_rng(replay_seed)
    spec = config.network_spec(space.shape, n_actions)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        q_network = build_network(spec).to(device)
    if init is not None:
        q_network.load_state_dict(init.state_dict())
    target_network = build_network(spec).to(device)
    target_network.load_state_dict(q_network.state_dict())
    optimizer = torch.optim.Adam(q_network.parameters(), lr=config.lr, fused=True)
    td_loss = F.smooth_l1_loss if config.loss == "huber" else F.mse_loss
    rb = ReplayBuffer.allocate(config.buffer_size, config.num_envs, space)

    obs, _ = env.reset()
    episode_return = np.zeros(config.num_envs, np.float32)
    finished_returns: list[float] = []
    updates, loss, q_mean = 0, torch.tensor(float("nan")), float("nan")
    iterations = config.total_steps // config.num_envs
    log_every, logged_episodes = max(1, iterations // log_rows), 0
    history: list[list] = []  # every [global_step, metrics] row logged so far, resumed runs' included
    parts = {"q_network": q_network, "target_network": target_network, "optimizer": optimizer,
             "explore": explore_rng, "replay": replay_rng, "buffer": rb, "env": env, "adversary": adversary,
             "extra_loss": extra_loss}
    resume = ResumeFile.at(checkpoint, "dqn", config)
    loop = resume.restore(parts) if resume is not None else None
    if loop is not None:
        if not has_state(env):
            raise ResumeFileError(f"resume file {resume.path}: this env cannot restore its episodes "
                                  "(no get_state/set_state), so the replay buffer's last row would not match it")
        obs, episode_return, finished_returns, history = loop["obs"], loop["episode_return"], loop["finished_returns"], loop["log"]
        updates, loss, q_mean, logged_episodes = loop["updates"], torch.tensor(loop["loss"]), loop["q_mean"], loop["logged_episodes"]
        replay(log, history)
    first, seconds_before = (loop["iteration"], loop["seconds"]) if loop is not None else (0, 0.0)
    save_every = checkpoint_every or max(1, iterations // 10)
    logged_at = (time.perf_counter(), first * config.num_envs)
    for iteration in range(first, iterations):
        step = iteration * config.num_envs
        epsilon = linear_schedule(config.start_e, config.end_e, config.exploration_fraction * config.total_steps, step)
        explore = explore_rng.random(config.num_envs) < epsilon
        actions = explore_rng.integers(n_actions, size=config.num_envs)
        if not explore.all():
            with torch.no_grad():
                greedy = q_network(to_unit_float(obs, space, device)).argmax(dim=1).cpu().numpy()
            actions = np.where(explore, actions, greedy)

        next_obs, rewards, terminated, truncated, info = env.step(actions)
        episode_return += rewards
        ended = terminated | truncated
        finished_returns.extend(episode_return[ended].tolist())
        episode_return[ended] = 0.0
        # info["final_obs"] is the true s' of an episode that just ended (next_obs is the next one's s0).
        rb.add(obs, actions, rewards, terminated, truncated, info["final_obs"])
        obs = next_obs

        if step >= config.learning_starts and len(rb) > 0 and iteration % config.train_frequency == 0:
            for _ in range(config.gradient_steps):
                b_obs, b_next_obs, b_actions, b_rewards, b_terminated = rb.sample(config.batch_size, replay_rng, device)
                with torch.no_grad():
                    target_max = target_network(b_next_obs).max(dim=1).values
                    td_target = b_rewards + config.gamma * target_max * (1.0 - b_terminated)
                q_sa = q_network(b_obs).gather(1, b_actions[:, None]).squeeze(1)
                loss = td_loss(q_sa, td_target)
                q_mean = float(q_sa.detach().mean())
                if adversary is not None:
                    b_adv = adversary(q_network, b_obs)
                    q_adv = q_network(b_adv).gather(1, b_actions[:, None]).squeeze(1)
                    w = adversary.clean_weight
                    loss = w * loss + (1.0 - w) * td_loss(q_adv, td_target)
                total = loss if extra_loss is None else loss + extra_loss(q_network, target_network)
                optimizer.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(q_network.parameters(), config.max_grad_norm)
                optimizer.step()
                updates += 1
                if updates % config.target_update_interval == 0:
                    target_network.load_state_dict(q_network.state_dict())
        if log is not None and ((iteration + 1) % log_every == 0 or iteration + 1 == iterations):
            now, global_step = time.perf_counter(), step + config.num_envs
            recent = finished_returns[logged_episodes:]
            history.append([global_step, {
                "charts/episodic_return": float(np.mean(recent)) if recent else float("nan"),
                "charts/episodes": float(len(finished_returns)),
                "losses/td_loss": float(loss.detach()),
                "losses/q_values": q_mean,
                "charts/epsilon": float(epsilon),
                "charts/SPS": (global_step - logged_at[1]) / max(now - logged_at[0], 1e-9),
            }])
            log(*history[-1])
            logged_episodes, logged_at = len(finished_returns), (now, global_step)
        if resume is not None and ((iteration + 1) % save_every == 0 or iteration + 1 == iterations):
            resume.save(parts, {"iteration": iteration + 1, "obs": obs, "episode_return": episode_return,
                                "finished_returns": finished_returns, "updates": updates, "loss": float(loss.detach()),
                                "q_mean": q_mean, "logged_episodes": logged_episodes, "log": history,
                                "seconds": seconds_before + time.perf_counter() - start_time})

    q_network.eval()
    info = {
        "spec": spec,
        "episodes": len(finished_returns),
        "train_return": float(np.mean(finished_returns[-100:])) if finished_returns else float("nan"),
        "updates": updates,
        "loss": float(loss.detach()),
        "resumed_from": first,
        "seconds": seconds_before + time.perf_counter() - start_time,
    }
    return q_network, info
