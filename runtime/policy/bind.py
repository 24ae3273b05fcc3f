"""Resolve every task's policy source into a network that maps observations to action logits.

* ``train(learner, ...)``: the checkpoint its training job wrote (`runtime.study.policies`, keyed by
  everything the weights depend on: env, reward, learner, hyper-parameters, seed), loaded by
  `load_trained`; every other source by `bind`:
* ``checkpoint("path")`` / ``checkpoint("path", arch = NAME)``: the file read by its content
  (`runtime.policy.foreign.load_policy_file`): our checkpoint, a Stable-Baselines3 zip, or a bare state dict
  of the named architecture (CleanRL's), loaded without running pickled code and checked to fit the env
  (a user env's float observations, which the study stores mapped into [0, 1], are mapped back to the
  env's own for another library's network: `native_observation_space`);
* ``rule("module:function")``: import the callable (the .kpr file's folder is first on the import path) and
  check its output on real observations. It receives a float32 numpy batch ``(B, *obs_shape)`` and
  returns action probabilities ``(B, |A|)``; it is not differentiable, so attacks treat it as a
  constant;
* ``module("module:function")``: import the factory as a rule is imported and call it, with
  ``(obs_shape, n_actions)`` when it takes two positional arguments, else with none
  (`runtime.policy.foreign.make_module`); the ``nn.Module`` it returns maps ``(B, *obs_shape)`` float32 in
  [0, 1] to ``(B, |A|)`` logits, and attacks differentiate through it.

Every failure is a `BindError` (`runtime.errors`, a `RunError`) that names the task and its position in
the .kpr file; where it comes from a checkpoint's, a module's or a rule's own failure, that error is its
``__cause__``. Every call of a
rule's or a module's code (its import, the factory, each batch it is called on) runs under the run's time
limit (`runtime.exec.usercode`, ``kprc run --call-timeout``); one that runs past it is a `BindError` while
binding, a `RuleError` later.
"""

from __future__ import annotations

import hashlib
import importlib
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from kprlang import ir
from runtime.policy.foreign import load_policy_file, make_module, module_digest
from runtime.errors import BindError, CheckpointError, ModuleError, RuleError
from runtime.policy.checkpoint import freeze, load_checkpoint
from runtime.exec.store import stable_hash
from runtime.exec.usercode import DEFAULT_CALL_TIMEOUT, CallTimeout, call_limited, timed_out


def where(program: ir.Program, span) -> str:
    return f"{program.path}:{span.line}:{span.col}"


@dataclass
class BoundPolicy:
    task: str
    net: nn.Module
    """``(B, *obs_shape)`` float in [0, 1] -> ``(B, |A|)`` logits (Q-values for DQN policies)."""
    source: str
    """``train``, ``checkpoint``, ``rule`` or ``module``."""
    key: str
    """What the policy's outputs depend on (a cache key for anything computed from them)."""
    spec: dict | None = None
    """The network spec (`runtime.policy.checkpoint.build_network`); None for a rule, a module, and a checkpoint
    in another library's format (a distilled student of it takes the env's default network)."""
    meta: dict | None = None
    """What the checkpoint says of its training (train return, seconds), if anything."""
    curve: Path | None = None
    """Its training curve (a metrics CSV), for a policy this study trained."""
    origin: dict[str, str] | None = None
    """Where a recycled policy (not ``train``) comes from, for the run log, the report and results.json:
    ``source`` and the checkpoint's absolute ``path`` and ``sha256``, or the rule's or module's ``ref``."""

    @property
    def differentiable(self) -> bool:
        return self.source != "rule"


class RulePolicy(nn.Module):
    """A hand-written callable as a module: logits ``log p`` of the probabilities it returns, computed
    outside autograd (a constant for every attack). Every call's output is checked: shape
    ``(B, n_actions)``, finite, non-negative; anything else (an exception, even `SystemExit`, raised by
    the rule included, or a call that runs past ``limit`` seconds) is a `RuleError` naming ``where``."""

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], n_actions: int, where: str,
                 limit: float | None = DEFAULT_CALL_TIMEOUT):
        super().__init__()
        self.fn, self.n_actions, self.where, self.limit = fn, n_actions, where, limit

    def probabilities(self, obs: np.ndarray) -> np.ndarray:
        """``obs`` float32 ``(B, *obs_shape)`` -> the rule's checked probabilities ``(B, n_actions)``."""
        try:
            out = np.asarray(call_limited(self.limit, self.fn, obs), dtype=np.float64)
        except KeyboardInterrupt:
            raise
        except CallTimeout as e:
            raise RuleError(f"{self.where} {timed_out(self.limit, e, len(obs))}") from None
        except BaseException as e:  # the user's code, SystemExit included: report, do not crash
            raise RuleError(f"{self.where} failed on a batch of {len(obs)} observations: {e!r}") from None
        if out.shape != (len(obs), self.n_actions):
            raise RuleError(f"{self.where} returned shape {out.shape} for {len(obs)} observations; "
                            f"expected ({len(obs)}, {self.n_actions}) action probabilities")
        if not np.all(np.isfinite(out)) or (out < 0).any():
            raise RuleError(f"{self.where} returned negative or non-finite probabilities")
        return out.astype(np.float32)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        probs = self.probabilities(obs.detach().cpu().numpy().astype(np.float32))
        return torch.from_numpy(np.log(np.clip(probs, 1e-8, None))).to(obs.device)


class LimitedModule(nn.Module):
    """A `module(...)` policy's network with each call under a time limit of ``limit`` seconds: one that
    runs past it is a `RuleError` naming ``where``."""

    def __init__(self, net: nn.Module, where: str, limit: float | None):
        super().__init__()
        self.net, self.where, self.limit = net, where, limit

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        try:
            return call_limited(self.limit, self.net, obs)
        except CallTimeout as e:
            raise RuleError(f"{self.where} {timed_out(self.limit, e, len(obs))}") from None


# ---- binding --------------------------------------------------------------------------------------


def _import(program: ir.Program, src: ir.RuleSource | ir.ModuleSource, at: str, limit: float | None) -> Callable:
    """The callable ``src`` names, imported with the .kpr file's folder on the import path, in at most
    ``limit`` seconds."""
    what = "rule" if isinstance(src, ir.RuleSource) else "module factory"
    folder = str(program.path.resolve().parent)
    if folder not in sys.path:  # first, as a user env's entry module: the module of this name there wins
        sys.path.insert(0, folder)
    try:
        module = call_limited(limit, importlib.import_module, src.module)
    except ImportError as e:
        raise BindError(f"{at}: cannot import {what} module '{src.module}': {e}") from None
    except KeyboardInterrupt:
        raise
    except CallTimeout as e:
        raise BindError(f"{at}: importing {what} module '{src.module}' {timed_out(limit, e)}") from None
    except BaseException as e:  # the module's own code failed while importing
        raise BindError(f"{at}: importing {what} module '{src.module}' failed: {e!r}") from None
    fn = getattr(module, src.function, None)
    if fn is None:
        raise BindError(f"{at}: module '{src.module}' has no function '{src.function}'")
    if not callable(fn):
        raise BindError(f"{at}: '{src.module}:{src.function}' is not callable")
    return fn


def observation_space(program: ir.Program, probe: np.ndarray) -> spaces.Box:
    """The env's observation space at the probe's shape: its adapter's dtype and bounds (what the
    runtime's unit floats are made of), the shape of ``probe`` ``(B, *obs_shape)`` (a budget may cap an
    env setting, such as the food court's image size, that the shape depends on)."""
    from runtime.envs import ADAPTERS

    if program.env.vocab is not None:  # a user env
        from runtime.envs.user import UserEnvAdapter

        return UserEnvAdapter.for_program(program).observation_space
    if program.env.name not in ADAPTERS:
        raise BindError(f"{where(program, program.env.span)}: env {program.env.name} has no runtime adapter")
    space = ADAPTERS[program.env.name](dict(program.env.params)).observation_space
    shape = tuple(probe.shape[1:])
    if tuple(space.shape) == shape:
        return space
    return spaces.Box(float(np.min(space.low)), float(np.max(space.high)), shape=shape, dtype=space.dtype)


def native_observation_space(program: ir.Program) -> spaces.Box | None:
    """A user env's own float observation space, which the runtime stores mapped into [0, 1]
    (`runtime.envs.user.to_unit_box`) and a policy trained elsewhere saw as it is (what
    `runtime.policy.foreign.load_policy_file` maps back to); None for every other env, whose observations the
    runtime stores as they are."""
    if program.env.vocab is None:
        return None
    from runtime.envs.user import UserEnvAdapter

    native = UserEnvAdapter.for_program(program).native_observation_space
    return None if np.issubdtype(native.dtype, np.integer) else native


def _source_digest(module: str) -> str | None:
    """The SHA-256 of an imported module's source file (None without one), part of a rule's key, so an
    edited rule is evaluated again rather than its old cells reused. Only that file: a helper module it
    imports is not followed."""
    origin = getattr(sys.modules.get(module), "__file__", None)
    path = Path(origin) if origin else None
    return hashlib.sha256(path.read_bytes()).hexdigest() if path is not None and path.is_file() else None


def bind(program: ir.Program, task: ir.Task, probe: np.ndarray, space: spaces.Box | None = None,
         call_timeout: float | None = DEFAULT_CALL_TIMEOUT) -> BoundPolicy:
    """The resolved policy of ``task``, whose source is a checkpoint, a rule or a module (a
    ``train(...)`` policy is `load_trained`'s), checked on ``probe`` observations ``(B, *obs_shape)``
    float32 in [0, 1]. ``space``: the env's observation space, for a checkpoint in another library's
    format (default: `observation_space`). ``call_timeout``: the seconds each call of a rule's or a
    module's code may take (None or 0: no limit)."""
    src = task.policy
    at = f"{where(program, task.span)}: task {task.name}"
    n_actions = program.env.n_actions
    if isinstance(src, ir.RuleSource):
        fn = _import(program, src, at, call_timeout)
        net = RulePolicy(fn, n_actions, f"{at}: rule '{src.module}:{src.function}'", call_timeout)
        try:
            net.probabilities(probe.copy())
        except RuleError as e:  # while binding, a BindError; the rule's own failure is its cause
            raise BindError(str(e)) from e
        return BoundPolicy(task.name, net, "rule", stable_hash(["rule", src.module, src.function,
                                                               _source_digest(src.module)]),
                           origin={"source": "rule", "ref": f"{src.module}:{src.function}"})
    if isinstance(src, ir.ModuleSource):
        ref = f"{src.module}:{src.function}"
        fn = _import(program, src, at, call_timeout)
        try:
            net = make_module(fn, ref, tuple(probe.shape[1:]), n_actions, probe, call_timeout)
        except ModuleError as e:
            raise BindError(f"{at}: {e}") from e
        return BoundPolicy(task.name, LimitedModule(net, f"{at}: module '{ref}'", call_timeout), "module",
                           stable_hash(["module", module_digest(ref, net)]), origin={"source": "module", "ref": ref})
    if isinstance(src, ir.CheckpointSource):
        path = src.path
        try:
            loaded = load_policy_file(path, space or observation_space(program, probe), n_actions, src.arch,
                                      native_observation_space(program))
        except CheckpointError as e:
            raise BindError(f"{at}: {e} (env {program.env.name})") from e
        freeze(loaded.net)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        key = stable_hash(["checkpoint", digest] if src.arch is None else ["checkpoint", digest, src.arch])
        return BoundPolicy(task.name, loaded.net, "checkpoint", key, loaded.spec, loaded.meta,
                           origin={"source": "checkpoint", "path": str(Path(path).resolve()), "sha256": digest})
    raise TypeError(f"{at}: a train(...) policy is loaded from its checkpoint by load_trained, not bound")


def load_trained(program: ir.Program, task: ir.Task, checkpoint: Path, curve: Path | None, probe: np.ndarray
                 ) -> BoundPolicy:
    """The policy a training job wrote to ``checkpoint`` for ``task``, checked to fit the env (``probe``
    as for `bind`), with its training ``curve`` (a metrics CSV) where there is one; its key is the
    checkpoint's file stem (the job's key)."""
    at = f"{where(program, task.span)}: task {task.name}"
    try:
        net, spec, meta = load_checkpoint(checkpoint, in_shape=list(probe.shape[1:]), n_actions=program.env.n_actions)
    except CheckpointError as e:
        raise BindError(f"{at}: {e} (env {program.env.name})") from e
    freeze(net)
    return BoundPolicy(task.name, net, "train", checkpoint.stem, spec, meta,
                       curve if curve is not None and curve.is_file() else None)
