"""PPO (Schulman et al., 2017) on any batched env of the study, in the style of CleanRL's ``ppo_atari_envpool.py``.

One file, top to bottom: the config, the actor-critic, GAE and the losses, the training loop. The
defaults are CleanRL's Atari settings ("The 37 implementation details of PPO", Huang et al. 2022).

Each update collects a rollout of ``num_steps`` vector steps from ``num_envs`` envs (``B = num_envs *
num_steps`` agent steps), sampling ``a ~ pi(.|s)``, and computes GAE advantages backwards in time::

    delta_t = r_t + gamma * (1 - d_t) * V(s_{t+1}) - V(s_t)
    A_t     = delta_t + gamma * lambda * (1 - d_t) * A_{t+1}          (A_T = 0 past the rollout)
    R_t     = A_t + V(s_t)                                             (the value target)

where ``d_t = 1`` when step t ended an episode *for learning*: terminated, truncated (CleanRL treats the
step limit as an end and never bootstraps it) or, with ``episodic_life``, the loss of a life
(``info["life_lost"]``, what CleanRL's EpisodicLifeEnv does; the env itself plays on to game over).
``V(s_T)`` is the value of the observation after the rollout's last step. With ``clip_rewards`` the
learner sees ``sign(r_t)``; the episode returns reported are the env's unclipped ones.

Then ``update_epochs`` passes over the rollout in ``num_minibatches`` shuffled minibatches, each one
Adam step (``lr`` linearly annealed to 0 over training, eps ``adam_eps``, gradient norm clipped to
``max_grad_norm``) on::

    rho    = pi(a|s) / pi_old(a|s)
    A_hat  = (A - mean(A)) / (std(A) + 1e-8)                           (per minibatch, norm_adv)
    L_pi   = mean( max(-A_hat * rho, -A_hat * clip(rho, 1 - c, 1 + c)) )
    L_V    = 0.5 * mean( max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2) )    (clip_vloss)
    H      = mean( entropy(pi(.|s)) )
    loss   = L_pi - ent_coef * H + vf_coef * L_V

with ``c = clip_coef``; with a ``target_kl``, the epochs stop once the last minibatch's approx_kl
exceeds it.

The network is CleanRL's Agent: a shared trunk with an actor head and a critic head, every layer
orthogonally initialised with zero biases (gain sqrt 2 in the trunk, 0.01 on the actor head, 1 on the
critic head). The actor is `runtime.policy.checkpoint.build_network` of `PPOConfig.network_spec` (nature_cnn:
Mnih et al.'s conv 32 8x8/4, conv 64 4x4/2, conv 64 3x3/1, Linear 512, the paper's appendix E; or an
MLP); the trunk is ``actor[:-1]`` and the critic one Linear on its features. `train_ppo` returns the
actor, whose logits are the policy used downstream.

Observations are stored in the env's own dtype (a rollout of uint8 frames stays uint8,
``(num_steps, num_envs, *obs_shape)``) and `runtime.envs.to_unit_float` scales them once, at the
network. Training curves are reported under CleanRL's metric names (``charts/episodic_return``,
``charts/episodic_length``, ``charts/learning_rate``, ``losses/value_loss``, ``losses/policy_loss``,
``losses/entropy``, ``losses/old_approx_kl``, ``losses/approx_kl``, ``losses/clipfrac``,
``losses/explained_variance``, ``charts/SPS``).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from runtime.envs import storage_high, to_unit_float, unit_float
from runtime.learn.common import Adversary, Log, MakeEnv, ResumeFile, has_state, replay
from runtime.policy.checkpoint import build_network


@dataclass(frozen=True)
class PPOConfig:
    """Every PPO hyper-parameter. The defaults are CleanRL's ``ppo_atari_envpool.py``."""

    total_steps: int = 10_000_000
    """agent steps, all parallel envs together (CleanRL's total_timesteps)"""
    num_envs: int = 8
    num_steps: int = 128
    """vector steps per rollout"""
    lr: float = 2.5e-4
    anneal_lr: bool = True
    """anneal the learning rate linearly from ``lr`` to 0 over the updates"""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    num_minibatches: int = 4
    update_epochs: int = 4
    norm_adv: bool = True
    """normalise the advantages per minibatch"""
    clip_coef: float = 0.1
    """the surrogate's (and the value's) clipping coefficient"""
    clip_vloss: bool = True
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float | None = None
    adam_eps: float = 1e-5
    episodic_life: bool = True
    """a life loss (``info["life_lost"]``) ends the episode for GAE, training only"""
    clip_rewards: bool = True
    """learn from ``sign(r)``, training only"""
    arch: Literal["nature_cnn", "mlp"] = "nature_cnn"
    hidden: tuple[int, ...] = (64, 64)
    """mlp only: the hidden widths (the critic reads the last one)"""
    checkpoint_every: int = 10
    """updates between resume files (with ``train_ppo(checkpoint=...)``)"""
    seed: int = 0

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_updates(self) -> int:
        return self.total_steps // self.batch_size

    def network_spec(self, obs_shape: tuple[int, ...], n_actions: int) -> dict[str, Any]:
        """The actor's spec for `runtime.policy.checkpoint.build_network`."""
        spec: dict[str, Any] = {"arch": self.arch, "in_shape": list(obs_shape), "n_actions": n_actions}
        if self.arch == "mlp":
            spec["hidden"] = list(self.hidden)
        return spec

    @classmethod
    def cpu(cls, **overrides: Any) -> PPOConfig:
        """CleanRL's Atari settings at 1M agent steps (4M frames, 976 updates): about an hour at the
        ~270 agent steps/s benchmarks/bench_ppo.py measured on Road Runner with one torch thread on a
        busy 2-core machine (the learner is ~70% of it)."""
        return replace(cls(total_steps=1_000_000), **overrides)

    @classmethod
    def smoke(cls, **overrides: Any) -> PPOConfig:
        """Four updates (4,096 agent steps): every code path, no learning to speak of."""
        return replace(cls(total_steps=4_096), **overrides)


class ActorCritic(nn.Module):
    """CleanRL's Agent around a `build_network` actor: ``trunk = actor[:-1]`` (shared features),
    ``head = actor[-1]`` (the logits) and ``critic``, a Linear from the features to one value."""

    def __init__(self, actor: nn.Sequential) -> None:
        super().__init__()
        self.trunk, self.head = actor[:-1], actor[-1]
        self.critic = nn.Linear(self.head.in_features, 1)
        self.channels_last = any(isinstance(m, nn.Conv2d) for m in self.trunk.modules())
        """Convolutions run in channels-last layout (weights and inputs; `train_ppo` converts the
        weights): the same values, measured 1.4x faster for a Nature CNN minibatch's forward and
        backward on one CPU thread (150 against 211 ms for 256 frames)."""

    def orthogonal_init(self) -> None:
        """Orthogonal weights (gain sqrt 2 in the trunk, 0.01 on the actor head, 1 on the critic), zero biases."""
        layers = [(m, math.sqrt(2)) for m in self.trunk.modules() if isinstance(m, (nn.Linear, nn.Conv2d))]
        for layer, gain in [*layers, (self.head, 0.01), (self.critic, 1.0)]:
            nn.init.orthogonal_(layer.weight, gain)
            nn.init.zeros_(layer.bias)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``x`` (B, *obs_shape) in [0, 1] -> log-probabilities (B, |A|) and values (B,)."""
        hidden = self.trunk(x.contiguous(memory_format=torch.channels_last) if self.channels_last else x)
        return F.log_softmax(self.head(hidden), dim=-1), self.critic(hidden).squeeze(-1)


def gae(rewards: Tensor, values: Tensor, dones: Tensor, next_value: Tensor, gamma: float, gae_lambda: float
        ) -> tuple[Tensor, Tensor]:
    """Advantages and value targets (the module docstring's A and R), each (T, N).

    ``rewards``, ``values`` (T, N) float; ``dones`` (T, N) float, 1 where step t ended an episode for
    learning; ``next_value`` (N,): V of the observation after the last step."""
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(len(rewards))):
        next_values = next_value if t == len(rewards) - 1 else values[t + 1]
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_values * nonterminal - values[t]
        advantages[t] = last = delta + gamma * gae_lambda * nonterminal * last
    return advantages, advantages + values


def learning_dones(terminated: np.ndarray, truncated: np.ndarray, info: dict[str, Any], episodic_life: bool) -> np.ndarray:
    """``d_t`` (n,) bool of one vector step: terminated or truncated (no bootstrap from the step limit,
    as CleanRL), or, with ``episodic_life``, a life lost (``info["life_lost"]``, where the env reports it)."""
    done = terminated | truncated
    if episodic_life and "life_lost" in info:
        done = done | np.asarray(info["life_lost"], bool)
    return done


def policy_loss(new_logprob: Tensor, old_logprob: Tensor, advantages: Tensor, clip_coef: float) -> tuple[Tensor, Tensor]:
    """The clipped surrogate ``L_pi`` (a scalar) over a minibatch (B,) of log-probabilities of the
    taken actions and (already normalised) advantages; also ``log rho`` (B,)."""
    logratio = new_logprob - old_logprob
    ratio = logratio.exp()
    loss = torch.max(-advantages * ratio, -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)).mean()
    return loss, logratio


def value_loss(new_value: Tensor, old_value: Tensor, returns: Tensor, clip_coef: float, clip_vloss: bool) -> Tensor:
    """``L_V`` (a scalar) over a minibatch (B,) of values, rollout values and value targets."""
    unclipped = (new_value - returns) ** 2
    if not clip_vloss:
        return 0.5 * unclipped.mean()
    clipped = (old_value + torch.clamp(new_value - old_value, -clip_coef, clip_coef) - returns) ** 2
    return 0.5 * torch.max(unclipped, clipped).mean()


def entropy(logprobs: Tensor) -> Tensor:
    """(B, |A|) log-probabilities -> (B,) entropies."""
    return -(logprobs.exp() * logprobs).sum(-1)


def minibatch_obs(b_obs: Tensor, idx: Tensor, high: float | None, channels_last: bool, device: str) -> Tensor:
    """Rows ``idx`` (M,) of the rollout's stored observations ``b_obs`` (B, *obs_shape) as the network's
    float32 input on ``device`` (`runtime.envs.unit_float`: divided by ``high`` once). Gathered and laid
    out channels-last while still in the stored dtype (a uint8 frame is a quarter of a float's bytes):
    measured 4.3 ms for 256 Atari frames against 8.9 ms gathering in numpy and converting the float copy."""
    x = b_obs.index_select(0, idx)
    if channels_last and x.dim() == 4:
        x = x.contiguous(memory_format=torch.channels_last)
    return unit_float(x.to(device), high)


def train_ppo(
    make_env: MakeEnv,
    config: PPOConfig = PPOConfig(),
    device: str = "cpu",
    log: Log | None = None,
    adversary: Adversary | None = None,
    log_rows: int = 100,
    checkpoint: str | os.PathLike | None = None,
    until: int | None = None,
) -> tuple[nn.Module, dict[str, Any]]:
    """Train an actor-critic on the episodes of ``make_env``; return the actor.

    Adversarial training (``adversary``, e.g. `runtime.learn.adversarial.UnionAdversary`): once per
    rollout, after GAE, the rollout's B observations are perturbed in minibatch-sized chunks against
    the actor as it is after the rollout (``s_adv = adversary(actor, s)``, float32, never
    re-quantised: ``B * prod(obs_shape) * 4`` bytes for the one rollout, 116 MB for 1024 Atari
    frames of 4 x 84 x 84). Each minibatch's loss is then::

        loss = w * (L_pi(s) - ent_coef * H(s)) + (1 - w) * (L_pi(s_adv) - ent_coef * H(s_adv)) + vf_coef * L_V(s)

    with ``w = adversary.clean_weight``, the perturbed terms taken with the same actions, old
    log-probabilities and normalised advantages; the value loss is on clean observations only and
    keeps its full weight (the critic is not attacked, so it learns as in plain PPO). Acting stays
    on clean observations; the logged losses and KL statistics are the clean ones.

    Deterministic for a given ``config.seed`` (and torch thread count): the env and the minibatch
    shuffles draw from numpy generators spawned from the seed, actions from a seeded
    `torch.Generator`, and the network is initialised under a forked, locally seeded torch RNG.

    With ``checkpoint``, every ``config.checkpoint_every`` updates and after the last one a resume
    file (`runtime.learn.common.ResumeFile`) is written atomically: the agent and the optimizer, the
    generators' states, the adversary's generator and attack counts, the env's ``get_state()`` where
    the env has one, and the loop's state between rollouts (update index, current observations,
    episode accumulators, finished episodes, the rows logged so far, the wall time so far). If the
    file exists, the run resumes from it (a `ResumeFileError` if it was written for another config) and ends
    exactly as an uninterrupted run would; an env without ``get_state``/``set_state`` restarts its
    episodes from a reset instead, and the resumed run is then not identical.

    ``until`` (agent steps, needs ``checkpoint``): stop after update ``until // batch_size`` (at most
    the config's last), write the resume file there and return the actor as it is at that point: a
    later call with the same checkpoint goes on from it, and the run is the same as if it had not
    stopped (the learning rate anneals over the config's updates, not to ``until``). This is how a
    policy is taken at stages of one training run (``benchmarks/vulnerability_curve.py``). A resume
    file already past ``until`` is a ValueError (the actor at ``until`` is gone).

    ``log`` receives about ``log_rows`` rows of training metrics (CleanRL's names, see the module
    docstring; losses of the update's last minibatch); it reads, never changes, the run. A resumed run
    first hands ``log`` the rows logged before the resume file was written, so its curve is whole.

    Returns the actor (eval mode, on ``device``) and an info dict: ``spec`` (the actor's spec for
    `runtime.policy.checkpoint.save_checkpoint`), ``episodes`` (training episodes finished, at game over),
    ``train_return`` (mean unclipped return of the last 100 of them), ``updates`` (PPO updates),
    ``gradient_steps``, ``global_step`` (agent steps), ``resumed_from`` (the update a resume file
    started at, else 0), ``seconds`` (wall time of training, the calls before a resume included),
    ``rollout_seconds`` and
    ``learn_seconds`` (its acting and learning parts).
    """
    if until is not None and checkpoint is None:
        raise ValueError("train_ppo(until=...) stops a run part-way: it needs a checkpoint to go on from")
    start_time = time.perf_counter()
    env_seed, shuffle_seed, action_seed = np.random.SeedSequence(config.seed).spawn(3)
    env = make_env(config.num_envs, np.random.default_rng(env_seed))
    space, n_actions = env.single_observation_space, int(env.single_action_space.n)
    shuffle_rng = np.random.default_rng(shuffle_seed)
    action_gen = torch.Generator().manual_seed(int(action_seed.generate_state(1, np.uint64)[0] >> 1))
    spec = config.network_spec(space.shape, n_actions)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        actor = build_network(spec)
        agent = ActorCritic(actor)
        agent.orthogonal_init()
    agent.to(device, memory_format=torch.channels_last if agent.channels_last else torch.contiguous_format)
    optimizer = torch.optim.Adam(agent.parameters(), lr=config.lr, eps=config.adam_eps, fused=True)

    n, steps, batch, minibatch = config.num_envs, config.num_steps, config.batch_size, config.minibatch_size
    high = storage_high(space)
    obs_buf = np.zeros((steps, n, *space.shape), space.dtype)
    actions_buf = np.zeros((steps, n), np.int64)
    logprobs_buf = np.zeros((steps, n), np.float32)
    values_buf = np.zeros((steps, n), np.float32)
    rewards_buf = np.zeros((steps, n), np.float32)
    dones_buf = np.zeros((steps, n), np.float32)
    adv_obs = torch.zeros((batch, *space.shape), dtype=torch.float32, device=device) if adversary is not None else None

    obs, _ = env.reset()
    episode_return, episode_length = np.zeros(n, np.float64), np.zeros(n, np.int64)
    finished_returns: list[float] = []
    finished_lengths: list[int] = []
    history: list[list] = []  # every [global_step, metrics] row logged so far, resumed runs' included
    parts = {"agent": agent, "optimizer": optimizer, "shuffle": shuffle_rng, "actions": action_gen,
             "adversary": adversary, "env": env}
    resume = ResumeFile.at(checkpoint, "ppo", config)
    loop = resume.restore(parts) if resume is not None else None
    if loop is not None:
        if has_state(env):  # else its episodes restart from the reset above
            obs, episode_return, episode_length = loop["obs"], loop["episode_return"], loop["episode_length"]
        finished_returns, finished_lengths, history = loop["finished_returns"], loop["finished_lengths"], loop["log"]
        replay(log, history)
    first_update, seconds_before = (loop["update"], loop["seconds"]) if loop is not None else (0, 0.0)

    def save(update: int) -> None:
        resume.save(parts, {"update": update, "obs": obs, "episode_return": episode_return,
                            "episode_length": episode_length, "finished_returns": finished_returns,
                            "finished_lengths": finished_lengths, "log": history,
                            "seconds": seconds_before + time.perf_counter() - start_time})

    iterations = config.num_updates
    last = iterations if until is None else min(iterations, until // batch)
    if first_update > last:
        raise ValueError(f"resume file {resume.path} is at update {first_update}, past until={until} agent steps (update {last})")
    log_every, logged_episodes = max(1, iterations // log_rows), len(finished_returns)
    logged_at = (time.perf_counter(), first_update * batch)
    rollout_seconds = learn_seconds = 0.0
    gradient_steps = 0
    for update in range(first_update, last):
        lr_now = config.lr * (1.0 - update / iterations) if config.anneal_lr else config.lr
        optimizer.param_groups[0]["lr"] = lr_now

        t0 = time.perf_counter()
        with torch.inference_mode():
            for step in range(steps):
                obs_buf[step] = obs
                logprobs, values = agent(to_unit_float(obs, space, device))
                actions = torch.multinomial(logprobs.exp().cpu(), 1, generator=action_gen).squeeze(1)
                actions_buf[step] = actions.numpy()
                logprobs_buf[step] = logprobs.cpu().gather(1, actions[:, None]).squeeze(1).numpy()
                values_buf[step] = values.cpu().numpy()

                obs, rewards, terminated, truncated, info = env.step(actions_buf[step])
                ended = terminated | truncated
                rewards_buf[step] = np.sign(rewards) if config.clip_rewards else rewards
                dones_buf[step] = learning_dones(terminated, truncated, info, config.episodic_life)
                episode_return += rewards
                episode_length += 1
                finished_returns.extend(episode_return[ended].tolist())
                finished_lengths.extend(episode_length[ended].tolist())
                episode_return[ended], episode_length[ended] = 0.0, 0
            next_value = agent(to_unit_float(obs, space, device))[1]
        advantages, returns = gae(torch.from_numpy(rewards_buf).to(device), torch.from_numpy(values_buf).to(device),
                                  torch.from_numpy(dones_buf).to(device), next_value.clone(), config.gamma, config.gae_lambda)
        t1 = time.perf_counter()
        rollout_seconds += t1 - t0

        b_obs = obs_buf.reshape(batch, *space.shape)
        b_obs_t = torch.from_numpy(b_obs)  # the same memory
        b_actions = torch.from_numpy(actions_buf.reshape(batch)).to(device)
        b_logprobs = torch.from_numpy(logprobs_buf.reshape(batch)).to(device)
        b_values = torch.from_numpy(values_buf.reshape(batch)).to(device)
        b_advantages, b_returns = advantages.reshape(batch), returns.reshape(batch)
        if adv_obs is not None:
            for start in range(0, batch, minibatch):
                adv_obs[start:start + minibatch] = adversary(actor, to_unit_float(b_obs[start:start + minibatch], space, device))

        clipfracs: list[float] = []
        b_inds = np.arange(batch)
        for _epoch in range(config.update_epochs):
            shuffle_rng.shuffle(b_inds)
            for start in range(0, batch, minibatch):
                mb = b_inds[start:start + minibatch]
                mb_t = torch.from_numpy(mb).to(device)
                mb_actions = b_actions[mb_t]
                new_logprobs, new_values = agent(minibatch_obs(b_obs_t, torch.from_numpy(mb), high, agent.channels_last, device))
                new_logprob = new_logprobs.gather(1, mb_actions[:, None]).squeeze(1)
                mb_advantages = b_advantages[mb_t]
                if config.norm_adv:
                    mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)
                pg_loss, logratio = policy_loss(new_logprob, b_logprobs[mb_t], mb_advantages, config.clip_coef)
                v_loss = value_loss(new_values, b_values[mb_t], b_returns[mb_t], config.clip_coef, config.clip_vloss)
                entropy_loss = entropy(new_logprobs).mean()
                loss = pg_loss - config.ent_coef * entropy_loss
                if adv_obs is not None:
                    adv_logprobs = F.log_softmax(actor(adv_obs[mb_t]), dim=-1)
                    adv_pg_loss, _ = policy_loss(adv_logprobs.gather(1, mb_actions[:, None]).squeeze(1), b_logprobs[mb_t],
                                                 mb_advantages, config.clip_coef)
                    w = adversary.clean_weight
                    loss = w * loss + (1.0 - w) * (adv_pg_loss - config.ent_coef * entropy(adv_logprobs).mean())
                loss = loss + config.vf_coef * v_loss
                with torch.no_grad():
                    ratio = logratio.exp()
                    old_approx_kl = (-logratio).mean()
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs.append(float(((ratio - 1.0).abs() > config.clip_coef).float().mean()))

                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), config.max_grad_norm)
                optimizer.step()
                gradient_steps += 1
            if config.target_kl is not None and approx_kl > config.target_kl:
                break
        learn_seconds += time.perf_counter() - t1

        if log is not None and ((update + 1) % log_every == 0 or update + 1 == iterations):
            now, global_step = time.perf_counter(), (update + 1) * batch
            y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
            var_y = np.var(y_true)
            recent_returns, recent_lengths = finished_returns[logged_episodes:], finished_lengths[logged_episodes:]
            metrics = {
                "charts/episodic_return": float(np.mean(recent_returns)) if recent_returns else float("nan"),
                "charts/episodic_length": float(np.mean(recent_lengths)) if recent_lengths else float("nan"),
                "charts/episodes": float(len(finished_returns)),
                "charts/learning_rate": lr_now,
                "losses/value_loss": float(v_loss.detach()),
                "losses/policy_loss": float(pg_loss.detach()),
                "losses/entropy": float(entropy_loss.detach()),
                "losses/old_approx_kl": float(old_approx_kl),
                "losses/approx_kl": float(approx_kl),
                "losses/clipfrac": float(np.mean(clipfracs)),
                "losses/explained_variance": float("nan") if var_y == 0 else float(1 - np.var(y_true - y_pred) / var_y),
                "charts/SPS": (global_step - logged_at[1]) / max(now - logged_at[0], 1e-9),
            }
            history.append([global_step, metrics])
            logged_episodes, logged_at = len(finished_returns), (now, global_step)
        if resume is not None and ((update + 1) % config.checkpoint_every == 0 or update + 1 in (iterations, last)):
            save(update + 1)  # after the update's row joined the history, before anyone reads it
        if history and history[-1][0] == (update + 1) * batch and log is not None:
            log(*history[-1])

    actor.to(memory_format=torch.contiguous_format).eval()
    info = {
        "spec": spec,
        "episodes": len(finished_returns),
        "train_return": float(np.mean(finished_returns[-100:])) if finished_returns else float("nan"),
        "updates": last,
        "gradient_steps": gradient_steps,
        "global_step": last * batch,
        "resumed_from": first_update,
        "seconds": seconds_before + time.perf_counter() - start_time,
        "rollout_seconds": rollout_seconds,
        "learn_seconds": learn_seconds,
    }
    return actor, info
