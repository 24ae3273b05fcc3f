"""Training a learned adversary (`runtime.attacks.learned`) against a frozen victim, with PPO.

The attacker's MDP (SA-MDP, Zhang et al. 2020; PA-AD's director MDP, Sun et al. 2022) is the task's
own, with the victim inside the dynamics: in state ``s`` the director picks a direction ``d`` (a target
action, or away from the victim's own), the directed PGD perturbs ``s`` along it on the *victim* (the
network the attack differentiates:
the main policy under ``target = main``, the method's own path under ``target = self``), the
*deployed* method acts on the perturbed observation, the environment steps on its action, and the
director is rewarded ``-r``, the negated main-task reward: minimising the victim's return is
maximising the director's. Nothing of the victim changes (its networks are in eval mode and get no
gradient step).

`AttackerEnv` is that MDP as a batched env, and `train_attacker` is `runtime.learn.ppo.train_ppo` on it:
the same PPO, config and resume files as every PPO policy.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import VectorEnv
from torch import Tensor, nn

from runtime.attacks import AttackSettings, directed_pgd
from runtime.attacks.learned import DirectedPGD
from runtime.envs import to_unit_float
from runtime.learn.common import Log, MakeEnv
from runtime.learn.ppo import PPOConfig, train_ppo
from runtime.policy.decider import Decider


class AttackerEnv(VectorEnv):
    """The attacker's MDP over a batch of the task's envs (the module docstring): its observations are
    the envs' (clean), its actions the ``|A| + 1`` directions of `runtime.attacks.learned.DirectedPGD`, its
    reward the envs' negated. ``info`` is the envs' own, so episode ends and same-step autoreset are theirs.

    Args:
        env: the task's batched envs (same-step autoreset).
        deployed: what acts on the perturbed observations (a method's ``act``).
        victim: what the perturbation is computed on: ``(B, *obs) -> (B, |A|)`` logits.
        actor: the directed PGD (its generator draws the random starts).
        device: where the networks run.
    """

    def __init__(self, env: VectorEnv, deployed: Decider, victim: Callable[[Tensor], Tensor], actor: DirectedPGD,
                 device: str = "cpu") -> None:
        self.env, self.deployed, self.victim, self.actor, self.device = env, deployed, victim, actor, device
        self.num_envs = env.num_envs
        self.single_observation_space = env.single_observation_space
        self.single_action_space = spaces.Discrete(int(env.single_action_space.n) + 1)
        self.observation_space = env.observation_space
        self.action_space = spaces.MultiDiscrete(np.full(self.num_envs, self.single_action_space.n))
        self._obs: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        self._obs, info = self.env.reset(seed=seed, options=options)
        return self._obs, info

    def step(self, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """The deployed method's step on ``DirectedPGD(victim, s, directions)``; the envs' reward negated."""
        with torch.inference_mode(False):  # PPO's rollout runs in inference mode; the attack differentiates
            x = to_unit_float(self._obs, self.single_observation_space, self.device)
            perturbed = self.actor(self.victim, x, torch.as_tensor(directions, device=self.device))
            with torch.no_grad():
                actions = self.deployed.act(perturbed).cpu().numpy()
        self._obs, rewards, terminated, truncated, info = self.env.step(actions)
        return self._obs, -np.asarray(rewards, np.float64), terminated, truncated, info

    def close(self, **kwargs: Any) -> None:
        self.env.close()


def train_attacker(make_env: MakeEnv, deployed: Decider, victim: Callable[[Tensor], Tensor], eps: float,
                   settings: AttackSettings, config: PPOConfig, device: str = "cpu", log: Log | None = None,
                   checkpoint: str | os.PathLike | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """The director of a learned adversary of ``deployed`` (perturbations computed on ``victim``) at
    radius ``eps``, trained by `train_ppo` with ``config`` on `AttackerEnv`; its actor is the one the
    evaluation's learned attack uses (`runtime.attacks.directed_pgd` of the protocol's ``settings``), its
    random starts drawn from a generator seeded by ``config.seed``. Returns `train_ppo`'s actor (the
    director: logits over directions) and info; ``info["train_return"]`` is the director's return, the
    victim's negated."""
    generator = torch.Generator(device=device).manual_seed(config.seed)
    actor = directed_pgd(eps, generator, settings)

    def attacked(num_envs: int, rng: np.random.Generator) -> AttackerEnv:
        return AttackerEnv(make_env(num_envs, rng), deployed, victim, actor, device)

    return train_ppo(attacked, config, device=device, log=log, checkpoint=checkpoint)


def director_record(config: PPOConfig) -> dict[str, Any]:
    """How a learned adversary's director is trained, as results.json's ``attack_protocol`` records it."""
    return {"learner": "ppo", "attacker_steps": config.total_steps, "envs": config.num_envs,
            "rollout_steps": config.num_steps, "arch": config.arch, "hidden": list(config.hidden), "lr": config.lr}
