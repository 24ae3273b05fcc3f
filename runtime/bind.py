"""Resolve every task's policy source into a network that maps observations to action logits.

* ``train(learner, ...)``: train it from the task's reward, cached under ``RUN/policies/`` keyed by a
  hash of everything the weights depend on (env, reward, learner, hyper-parameters, seed), so a changed
  reward retrains only that policy and a rerun (or a resumed run) trains nothing twice;
* ``checkpoint("path")``: load it with ``torch.load(weights_only=True)`` and check it fits the env;
* ``rule("module:function")``: import the callable (the .kpr file's folder is on the import path) and
  check its output on real observations. It receives a float32 numpy batch ``(B, *obs_shape)`` and
  returns action probabilities ``(B, |A|)``; it is not differentiable, so attacks treat it as a
  constant.

Every failure is a `BindError` that names the task and its position in the .kpr file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from kprlang import ir
from runtime.budgets import Budget
from runtime.learn.adversarial import AdversarialConfig, UnionAdversary
from runtime.learn.dqn import DQNConfig, train_dqn
from runtime.parallel import run_parallel
from runtime.policies import CheckpointError, freeze, load_checkpoint, save_checkpoint


class BindError(Exception):
    """A policy source that cannot be resolved; the message names the task and the file position."""


def where(program: ir.Program, span) -> str:
    return f"{program.path}:{span.line}:{span.col}"


def stable_hash(data: Any) -> str:
    """A short hex digest of JSON-able ``data`` that is the same in every process and on every run."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def derive_seed(master: int, *names: object) -> int:
    """A 31-bit seed for one artifact, a pure function of the master seed and the artifact's names."""
    return int(stable_hash([master, *names]), 16) % (2**31 - 1)


@dataclass
class BoundPolicy:
    task: str
    net: nn.Module
    """``(B, *obs_shape)`` float in [0, 1] -> ``(B, |A|)`` logits (Q-values for DQN policies)."""
    source: str
    """``train``, ``checkpoint`` or ``rule``."""
    key: str
    """What the policy's outputs depend on (a cache key for anything computed from them)."""
    spec: dict | None = None
    """The network spec (`runtime.policies.build_network`); None for a rule."""
    meta: dict | None = None
    """What the checkpoint says of its training (train return, seconds), if anything."""

    @property
    def differentiable(self) -> bool:
        return self.source != "rule"


class RulePolicy(nn.Module):
    """A hand-written callable as a module: logits ``log p`` of the probabilities it returns, computed
    outside autograd (a constant for every attack)."""

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray]):
        super().__init__()
        self.fn = fn

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        probs = np.asarray(self.fn(obs.detach().cpu().numpy().astype(np.float32)), dtype=np.float32)
        return torch.from_numpy(np.log(np.clip(probs, 1e-8, None))).to(obs.device)


# ---- training -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainJob:
    """One policy to train: everything `train_dqn` needs, and where the checkpoint goes."""

    task: str
    reward: ir.Reward
    config: DQNConfig
    env_params: dict
    path: Path
    adversarial: AdversarialConfig | None = None
    """Train with attack-agnostic adversarial training (`runtime.learn.adversarial`)."""


def dqn_config(budget: Budget, options: dict, seed: int) -> DQNConfig:
    """The budget's DQN preset with the task's `train(dqn, ...)` options applied."""
    rename = {"steps": "total_steps"}
    overrides = {rename.get(k, k): v for k, v in options.items()}
    overrides.setdefault("seed", seed)
    return dataclasses.replace(budget.dqn, **overrides)


def _train(job: TrainJob) -> None:
    """Worker: train one DQN policy and write its checkpoint atomically."""
    adversary = UnionAdversary(job.adversarial) if job.adversarial is not None else None
    net, info = train_dqn(job.reward, job.config, size=job.env_params["size"], max_steps=job.env_params["max_steps"],
                          adversary=adversary)
    meta = {"task": job.task, "reward": str(job.reward), "config": dataclasses.asdict(job.config),
            "train_return": info["train_return"], "seconds": info["seconds"]}
    if adversary is not None:
        meta["adversarial"] = {**dataclasses.asdict(job.adversarial), "attacks": list(job.adversarial.attacks),
                               "minibatches": adversary.counts}
    save_checkpoint(job.path, net, info["spec"], meta)


def train_missing(jobs: list[TrainJob], workers: int, progress: Callable[[str], None] | None = None) -> None:
    """Train the jobs whose checkpoint is not there yet, ``workers`` at a time in fresh processes."""
    todo = [j for j in jobs if not j.path.exists()]
    todo.sort(key=lambda j: j.adversarial is None)  # the longest (~10x a plain policy) first: no idle worker at the end
    run_parallel(_train, todo, workers, lambda job, _: progress(job.task) if progress else None)


# ---- binding --------------------------------------------------------------------------------------


def train_job(program: ir.Program, task: ir.Task, budget: Budget, seed: int, run_dir: Path,
              member: int = 0, adversarial: float | None = None) -> TrainJob:
    """The training job for a `train(...)` task (``member`` > 0: another seed of it, for the ensemble;
    ``adversarial``: an adversarially trained copy at that eps, `runtime.learn.adversarial`)."""
    assert isinstance(task.policy, ir.TrainSource)
    if task.policy.learner != "dqn":
        raise BindError(f"{where(program, task.span)}: task {task.name}: learner '{task.policy.learner}' "
                        f"is not available for env {program.env.name} (it trains with dqn)")
    name = task.name if member == 0 else f"{task.name}-seed{member}"
    adv = None
    if adversarial is not None:
        name = f"{name}-adversarial"
        adv = AdversarialConfig(eps=adversarial, seed=derive_seed(seed, "adversary", name))
    config = dqn_config(budget, task.policy.options, derive_seed(seed, "policy", task.name, member))
    key = stable_hash({"env": program.env.name, "params": program.env.params, "reward": str(task.reward),
                       "learner": "dqn", "config": dataclasses.asdict(config),
                       **({"adversarial": dataclasses.asdict(adv)} if adv is not None else {})})
    return TrainJob(task=name, reward=task.reward, config=config, env_params=dict(program.env.params),
                    path=run_dir / "policies" / f"{name}-{key}.pt", adversarial=adv)


def bind(program: ir.Program, task: ir.Task, job: TrainJob | None, probe: np.ndarray) -> BoundPolicy:
    """The resolved policy of ``task`` (its training ``job`` must have run), checked on ``probe``
    observations ``(B, *obs_shape)``."""
    src = task.policy
    at = f"{where(program, task.span)}: task {task.name}"
    n_actions = program.env.n_actions
    if isinstance(src, ir.RuleSource):
        folder = str(program.path.resolve().parent)
        if folder not in sys.path:
            sys.path.append(folder)
        try:
            fn = getattr(importlib.import_module(src.module), src.function)
        except ImportError as e:
            raise BindError(f"{at}: cannot import rule module '{src.module}': {e}") from None
        except AttributeError:
            raise BindError(f"{at}: module '{src.module}' has no function '{src.function}'") from None
        if not callable(fn):
            raise BindError(f"{at}: '{src.module}:{src.function}' is not callable")
        net: nn.Module = RulePolicy(fn)
        try:
            out = np.asarray(fn(probe.copy()))
        except Exception as e:  # the user's code: report, do not crash
            raise BindError(f"{at}: rule '{src.module}:{src.function}' failed on a batch of observations: {e!r}") from None
        if out.shape != (probe.shape[0], n_actions):
            raise BindError(f"{at}: rule '{src.module}:{src.function}' returned shape {out.shape} for "
                            f"{probe.shape[0]} observations; expected ({probe.shape[0]}, {n_actions}) action probabilities")
        if not np.all(np.isfinite(out)) or (out < 0).any():
            raise BindError(f"{at}: rule '{src.module}:{src.function}' returned negative or non-finite probabilities")
        return BoundPolicy(task.name, net, "rule", stable_hash(["rule", src.module, src.function]))
    path = src.path if isinstance(src, ir.CheckpointSource) else job.path
    try:
        net, spec, meta = load_checkpoint(path)
    except CheckpointError as e:
        raise BindError(f"{at}: {e}") from None
    want = list(probe.shape[1:])
    if list(spec.get("in_shape", [])) != want or int(spec.get("n_actions", -1)) != n_actions:
        raise BindError(f"{at}: checkpoint {path} takes observations {spec.get('in_shape')} and gives "
                        f"{spec.get('n_actions')} actions; env {program.env.name} has {want} and {n_actions}")
    freeze(net)
    if isinstance(src, ir.CheckpointSource):
        key = stable_hash(["checkpoint", hashlib.sha256(path.read_bytes()).hexdigest()])
        return BoundPolicy(task.name, net, "checkpoint", key, spec, meta)
    return BoundPolicy(task.name, net, "train", path.stem, spec, meta)
