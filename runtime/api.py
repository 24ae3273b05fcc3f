"""Use a finished run from Python: load any method the study evaluated and deploy it.

::

    from runtime import load_policy, run_episode

    policy = load_policy("runs/goalgrid-cpu", "kpr", level="high")
    env = policy.make_env()                       # the env the study evaluated in, one episode at a time
    episode = run_episode(env, policy, seed=0)    # total_reward, length, success, ...
    actions = policy.act(obs)                     # raw observations in (uint8 frames ...), actions out
    logits = policy.logits(x)                     # differentiable w.r.t. the float input x in [0, 1]

`load_policy` rebuilds the method exactly as the study built it (`runtime.study.stored_methods`: the
study's stages in the study's order, computing nothing), from the run directory's artifacts, found by their keys (`runtime.exec.store`), and the ``.kpr`` file the run recorded
(`runtime.results.RunSource`). It never trains: a missing or unreadable artifact, or one changed since the
run published it (its SHA-256, `runtime.exec.store.Artifact.verify`), is a `MissingArtifactError` naming the
file, an unknown method, level, draw or seed an `UnknownPolicyError` listing the valid ones, anything else
about the run directory a `RunDirError` (their base).

Like ``kprc run``, loading imports the rule modules (``rule(...)``, ``module(...)``) the ``.kpr`` file
names: load only runs whose rules you trust. Checkpoints are read with ``weights_only=True``.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import VectorEnv
from pydantic import ValidationError
from torch import Tensor, nn

from kprlang import ir
from kprlang.compiler import compile_file
from runtime.study.budgets import Budget
from runtime.envs import EnvAdapter, storage_high, to_unit_float, unit_float
from runtime.errors import CheckpointError, DamagedArtifactError, MissingArtifactError, RunDirError, RunError, UnknownPolicyError
from runtime.policy.checkpoint import freeze, load_into, read_checkpoint
from runtime.policy.decider import Decider
from runtime.results import Results, RunSource
from runtime.exec.store import Artifact, stable_hash
from runtime.study import stored_methods
from runtime.study.models import MethodSpec
from runtime.study.plan import StudyPlan, make_plan
from runtime.study.policies import TrainJob


@dataclass(frozen=True)
class PolicyRef:
    """One evaluated decision maker of a run: a method (a `kprlang.registry.METHODS` key, as in the rows
    of ``results.json``), its knowledge level (rule set) where it has one, and the draw of a sampled level."""

    method: str
    level: str | None = None
    draw: int | None = None

    def __str__(self) -> str:
        parts = [self.method] + ([f"level={self.level!r}"] if self.level is not None else []) \
            + ([f"draw={self.draw}"] if self.draw is not None else [])
        return " ".join(parts)


def _read_results(run_dir: Path) -> Results:
    path = run_dir / "results.json"
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir} is not a directory: pass the run directory `kprc run` wrote (its --out)")
    try:
        return Results.model_validate_json(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunDirError(f"{path} does not exist: {run_dir} is not a finished run (`kprc run` writes results.json "
                          "last; rerun the same command to finish it)") from None
    except OSError as e:
        raise RunDirError(f"{path} cannot be read: {e.strerror}") from None
    except ValidationError as e:
        raise RunDirError(f"{path} is not a results file of this version ({e.error_count()} errors)") from None


def list_policies(run_dir: str | Path) -> list[PolicyRef]:
    """What `load_policy` can load from a finished run: every (method, level, draw) its results hold, in
    report order. Reads ``results.json`` only."""
    results = _read_results(Path(run_dir))
    return list(dict.fromkeys(PolicyRef(r.method, r.level, r.draw) for r in results.rows))


def _choose(refs: list[PolicyRef], method: str, level: str | None, draw: int | None, last_level: str) -> PolicyRef:
    """The one ref ``(method, level, draw)`` names; ``level`` None: the method's only level, or the last
    level (the study's headline, evaluated under every condition); an `UnknownPolicyError` otherwise."""
    if method not in {r.method for r in refs}:
        methods = list(dict.fromkeys(r.method for r in refs))
        raise UnknownPolicyError(f"method {method!r} is not in this run; it has {', '.join(methods)}", methods)
    mine = [r for r in refs if r.method == method]
    levels = list(dict.fromkeys(r.level for r in mine))
    if level is None:
        level = levels[0] if len(levels) == 1 else last_level
    if level not in levels:
        shown = [str(lv) for lv in levels]
        what = "has no level (pass level=None)" if levels == [None] else f"has the levels {', '.join(shown)}"
        raise UnknownPolicyError(f"method {method!r} at level {level!r} is not in this run; {method} {what}",
                                 [str(r) for r in mine])
    at = [r for r in mine if r.level == level]
    draws = [r.draw for r in at]
    if draw is None and draws != [None]:
        raise UnknownPolicyError(f"level {level!r} is sampled ({len(draws)} draws): pass draw= one of "
                                 f"{', '.join(map(str, draws))}", [str(r) for r in at])
    chosen = next((r for r in at if r.draw == draw), None)
    if chosen is None:
        valid = "it is not sampled (pass draw=None)" if draws == [None] else f"its draws are {', '.join(map(str, draws))}"
        raise UnknownPolicyError(f"level {level!r} has no draw {draw}; {valid}", [str(r) for r in at])
    return chosen


@dataclass(frozen=True)
class _Hints:
    """Why a keyed artifact may be missing, for `MissingArtifactError` messages."""

    run_dir: Path
    program: Path
    source: RunSource | None
    budget: Budget

    def missing(self, artifact: Artifact, what: str) -> MissingArtifactError:
        path = artifact.path
        reasons = []
        others = sorted(p.name for p in path.parent.glob(f"{artifact.name}-*{path.suffix}")
                        if p != path and p.stem.rsplit("-", 1)[0] == artifact.name)  # not kpr-two-no-state for kpr-two
        if others:  # for the message only: the artifact itself is found by its key
            reasons.append(f"{path.parent.name}/ holds {', '.join(others[:3])} of that name with another key, made "
                           "from other inputs than this .kpr file and budget give now (stale)")
        if self.source is not None and self.source.sha256 is not None:
            try:
                now = hashlib.sha256(self.program.read_bytes()).hexdigest()
            except OSError:
                now = None
            if now != self.source.sha256:
                reasons.append(f"{self.program} has changed since the run (SHA-256 then {self.source.sha256[:12]}, "
                               f"now {(now or 'unreadable')[:12]}): load with the file as it was")
        if self.source is not None and self.source.budget_key != stable_hash(self.budget):
            reasons.append(f"the budget {self.budget.name!r} is not the one the run used (the preset changed since, "
                           "or the run was given a Budget of its own: pass it as budget=)")
        if not reasons:
            reasons.append(f"rerun `kprc run {self.program} --budget {self.budget.name} --out {self.run_dir}` to "
                           "rebuild what is missing (everything else is reused)")
        return MissingArtifactError(path, f"{path}: {what} is missing from the run directory; " + "; ".join(reasons))

    def unreadable(self, path: Path, what: str, error: Exception) -> MissingArtifactError:
        return MissingArtifactError(path, f"{path}: {what} cannot be read back ({error}); rerun `kprc run "
                                          f"{self.program} --budget {self.budget.name} --out {self.run_dir}` to rebuild it")

    def require_trained(self, plan: StudyPlan, jobs: list[TrainJob]) -> None:
        """`train_policies`'s ``ensure`` that never trains: every job's checkpoint must be there and readable."""
        for job in jobs:
            what = f"the trained policy {job.task!r}"
            if not job.artifact.path.is_file():
                raise self.missing(job.artifact, what)
            try:
                job.artifact.verify()
                read_checkpoint(job.artifact.path)
            except (CheckpointError, DamagedArtifactError) as e:
                raise self.unreadable(job.artifact.path, what, e) from None

    def load(self, artifact: Artifact, module: nn.Module, spec: dict, what: str) -> None:
        """``module`` (built from ``spec``) loaded from ``artifact``, never moving nor rebuilding it."""
        if not artifact.path.is_file():
            raise self.missing(artifact, what)
        try:
            artifact.verify()
            load_into(artifact.path, module, spec)
        except (CheckpointError, DamagedArtifactError) as e:
            raise self.unreadable(artifact.path, what, e) from None


def load_policy(run_dir: str | Path, method: str = "kpr", level: str | None = None, *, draw: int | None = None,
                seed: int | None = None, device: str = "cpu", program: str | Path | None = None,
                budget: Budget | None = None) -> LoadedPolicy:
    """One method of a finished run, rebuilt from its artifacts as the study built it.

    Args:
        run_dir: the run directory (``kprc run --out``).
        method: a method as the run's results name it: ``main``, ``ensemble``, ``distillation``,
            ``adversarial``, ``mlp_fusion``, ``kpr``, ``kpr_no_state``, ``kpr_at``, ``kpr_members`` (those the
            study ran; `list_policies` lists them).
        level: the knowledge level (rule set) of ``kpr`` / ``kpr_at`` / ``kpr_members``; None: the experiment's
            last level (the one every condition evaluates; ``mlp_fusion`` and ``kpr_no_state`` have only that one).
            Methods without a level take None.
        draw: the draw of a sampled level (``rules low = sample(...)``); required for those, else None.
        seed: the study seed (replicate); None: the run's first.
        device: where the policy computes (the run's own device is only part of the artifacts' keys).
        program: the ``.kpr`` file, where it has moved since the run (default: the one the run recorded).
        budget: the `Budget` object, for a run given one of its own (default: the preset the run names).

    Raises:
        RunDirError: no finished run there, or one written before runs recorded their source (and no
            ``program`` given), or its ``.kpr`` file does not compile or run any more.
        UnknownPolicyError: no such method, level, draw or seed (the message lists the valid ones).
        MissingArtifactError: an artifact the method needs is missing or unreadable (the message names
            the file, and says whether the ``.kpr`` file or the budget has changed since the run).
    """
    run_dir = Path(run_dir)
    results = _read_results(run_dir)
    source = results.source
    if program is None:
        if source is None:
            raise RunDirError(f"{run_dir / 'results.json'} does not record which .kpr file made it (written by an "
                              f"older kprc run): rerun `kprc run {results.program} --budget {results.budget} --out "
                              f"{run_dir}` (it retrains nothing and records it), or pass program=")
        program = source.program
    compiled = compile_file(program)
    if compiled.program is None:
        first = compiled.diagnostics[0] if compiled.diagnostics else None
        raise RunDirError(f"{program}, the .kpr file of {run_dir}, does not compile"
                          + (f": {first.code} {first.message}" if first is not None else "")
                          + " (pass the file the run was made from as program=)")
    prog: ir.Program = compiled.program
    if prog.env.name != results.env:
        raise RunDirError(f"{program} studies env {prog.env.name}, the run in {run_dir} env {results.env}")
    if seed is None:
        seed = results.seeds[0]
    if seed not in results.seeds:
        seeds = [str(s) for s in results.seeds]
        raise UnknownPolicyError(f"seed {seed} is not in this run; its seeds are {', '.join(seeds)}", seeds)
    try:
        plan = make_plan(prog, out=run_dir, budget=budget or results.budget, episodes=results.episodes, seeds=results.seeds)
    except RunError as e:  # the file no longer plans as the run did; the plan's own error is the cause
        raise RunDirError(f"{program}: {e}") from e
    except KeyError:
        raise RunDirError(f"the run's budget {results.budget!r} is not a preset of env {prog.env.name}: pass the "
                          "Budget it ran with as budget=") from None
    plan = dataclasses.replace(plan.at(seed), device=results.device)  # the run's device: part of the keys
    ref = _choose(list(dict.fromkeys(PolicyRef(r.method, r.level, r.draw) for r in results.rows if r.seed == seed)),
                  method, level, draw, plan.levels[-1].name)
    hints = _Hints(run_dir, Path(program), source, plan.budget)

    try:
        stored = stored_methods(plan, ensure=hints.require_trained, device=device)
    except RunDirError:  # an artifact missing or changed (`_Hints`): already the typed error
        raise
    except RunError as e:  # a checkpoint(...) or rule(...) source of the .kpr that no longer binds
        raise RunDirError(str(e)) from e
    space, encoder, built = stored.observation_space, stored.encoder, stored.assembly
    spec = next((m for m in built.methods if (m.method, m.level, m.draw) == (ref.method, ref.level, ref.draw)), None)
    if spec is None:
        raise RunDirError(f"{program} no longer has {ref} (the run's results have it): the file has changed since "
                          "the run")
    fit = built.fit_of(spec)
    if fit is not None:
        if fit.use_z:
            hints.load(encoder.artifact, encoder.vae, encoder.spec, "the state VAE")
            freeze(encoder.vae)
        hints.load(fit.artifact, fit.model, fit.spec, f"the fusion network of {ref}")
        freeze(fit.model.to(device))
    if spec.method == "distillation" and built.distillation is not None:
        student = built.distillation
        hints.load(student.artifact, student.student, student.spec, "the distilled student")
        freeze(student.student)
    return LoadedPolicy(spec, seed=seed, run_dir=run_dir, observation_space=space, adapter=plan.adapter,
                        reward=prog.main.reward, action_meanings=prog.env.action_meanings, device=device)


class LoadedPolicy:
    """A method of a finished run, as the study evaluated it (`load_policy` makes these).

    Observations come in as the env emits them, one ``(*obs_shape)`` or a batch ``(B, *obs_shape)``,
    numpy or torch: integer observations (uint8 frames, {0, 1} planes) are divided by the observation
    space's upper bound exactly as the study does (`runtime.envs.to_unit_float`); floating-point input is
    taken as the networks' own input, already in [0, 1] (what an attack perturbs). A user env's float
    observations are stored mapped into [0, 1] (`runtime.envs.user.to_unit_box`): `make_env` emits them
    so, and `from_native` maps what the env itself emits; values outside [0, 1] are refused.

    * `act`: the method's decisions (greedy argmax; the ensemble's majority vote; KPR's vote of eq. 8),
      what the study evaluated: ``(B,)`` int64 numpy, or one np.int64 for one observation;
    * `logits`: its differentiable path ``(B, |A|)`` (or ``(|A|,)``), what an adaptive (``target = self``)
      attack differentiates. For the main policy, the student, the adversarial copy and MLP fusion its
      argmax is `act`; for the ensemble it is the members' mean logits and for KPR the mean
      log-probability of the formulas the vote keeps, whose argmax may differ from the vote;
    * `predict`: Stable-Baselines3's ``predict`` signature, so ``evaluate_policy(policy, env)`` runs it;
    * `make_env`: the env the study evaluated in (its settings, the main task's reward), one episode at a time.
    """

    def __init__(self, spec: MethodSpec, *, seed: int, run_dir: Path, observation_space: spaces.Box,
                 adapter: EnvAdapter, reward: ir.Reward, action_meanings: Sequence[str], device: str) -> None:
        self.method: str = spec.method
        self.level: str | None = spec.level
        self.draw: int | None = spec.draw
        self.seed = seed
        self.run_dir = run_dir
        self.decider: Decider = spec.decider
        """The study's own decision maker (`runtime.fusion.methods`): ``act``/``logits`` on the float input."""
        self.key = spec.key
        """What its decisions are a function of (the study's method key, part of its evaluation cells' keys)."""
        self.observation_space = observation_space
        self.n_actions = len(action_meanings)
        self.action_meanings = tuple(action_meanings)
        self.device = device
        self._adapter, self._reward = adapter, reward
        self._high = storage_high(observation_space)

    def __repr__(self) -> str:
        return (f"LoadedPolicy({PolicyRef(self.method, self.level, self.draw)}, seed={self.seed}, "
                f"run_dir={str(self.run_dir)!r}, obs {tuple(self.observation_space.shape)} "
                f"{self.observation_space.dtype}, {self.n_actions} actions)")

    def from_native(self, obs: np.ndarray | Sequence) -> np.ndarray:
        """Observations (one, or a batch) as the env itself emits them -> as the study stored them, what
        `act`, `logits` and `predict` read: a user env's float observations mapped into [0, 1], the
        built-in envs' as they are."""
        return self._adapter.from_native(np.asarray(obs))

    def unit(self, obs: np.ndarray | Tensor | Sequence) -> Tensor:
        """The networks' input: ``obs`` as a float32 batch ``(B, *obs_shape)`` in [0, 1] on the policy's
        device (one observation becomes a batch of one). A float tensor passes as it is (its autograd
        graph kept); a ValueError names a wrong shape or float input outside [0, 1] for an integer space."""
        return self._prepare(obs)[0]

    def _prepare(self, obs: np.ndarray | Tensor | Sequence) -> tuple[Tensor, bool]:
        shape = tuple(self.observation_space.shape)
        if not isinstance(obs, (np.ndarray, Tensor)):
            obs = np.asarray(obs)
        if tuple(obs.shape) == shape:
            single = True
        elif tuple(obs.shape[1:]) == shape:
            single = False
        else:
            raise ValueError(f"observations must be {shape} or (B, *{shape}), got {tuple(obs.shape)}")
        floating = obs.is_floating_point() if isinstance(obs, Tensor) else np.issubdtype(obs.dtype, np.floating)
        if floating:
            x = torch.as_tensor(obs).to(device=self.device, dtype=torch.float32)
            low, high = (float(x.detach().min()), float(x.detach().max())) if x.numel() else (0.0, 0.0)
            if self._high is not None and (low < 0.0 or high > 1.0):
                raise ValueError(f"float observations must be the networks' input in [0, 1] (this env stores "
                                 f"{self.observation_space.dtype} up to {self._high:g}: pass those as they are), "
                                 f"got values in [{low:g}, {high:g}]")
            if self._high is None and (low < 0.0 or high > 1.0):
                raise ValueError(f"observations must be in [0, 1], as the study stored them, got values in "
                                 f"[{low:g}, {high:g}]: map the env's own observations with "
                                 f"policy.from_native(obs), or step policy.make_env()")
        elif isinstance(obs, Tensor):
            x = unit_float(obs.to(self.device), self._high)
        else:
            x = to_unit_float(obs, self.observation_space, self.device)
        return (x.unsqueeze(0) if single else x), single

    def logits(self, obs: np.ndarray | Tensor | Sequence) -> Tensor:
        """``(B, |A|)`` (``(|A|,)`` for one observation): the method's differentiable path, with gradients
        w.r.t. a float input tensor that requires them (see the class docstring)."""
        x, single = self._prepare(obs)
        out = self.decider.logits(x)
        return out[0] if single else out

    def act(self, obs: np.ndarray | Tensor | Sequence) -> np.ndarray | np.int64:
        """The method's actions: ``(B,)`` int64, or one np.int64 for one observation."""
        x, single = self._prepare(obs)
        with torch.no_grad():
            actions = self.decider.act(x).cpu().numpy().astype(np.int64)
        return actions[0] if single else actions

    def predict(self, observation: np.ndarray | Tensor, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        """Stable-Baselines3's ``model.predict``: ``(actions, None)`` (the methods keep no state)."""
        if not deterministic:
            raise ValueError("the study's methods act greedily (or by their vote): there is no stochastic "
                             "policy to sample; call predict with deterministic=True")
        return np.asarray(self.act(observation)), None

    def make_env(self, seed: int | None = None) -> StudyEnv:
        """The env the study evaluated this policy in (see `StudyEnv`); ``seed`` seeds its episodes until
        a ``reset(seed=...)``."""
        return StudyEnv(self._adapter, self._reward, seed)


class StudyEnv(gymnasium.Env):
    """One episode at a time of the env the study trained and evaluated in: the adapter's batched env
    (`runtime.envs.EnvAdapter.make`, the run's env settings, the main task's reward, every
    preprocessing step such as Atari's frame stack) with one episode, as a gymnasium `Env`.

    ``reset(seed=s)`` restarts the episode stream from ``s`` (deterministically); ``step`` returns the
    batch's info for this episode (arrays indexed at it) plus ``"is_success"`` (the adapter's success:
    the episode ended on this step by achieving the main task) and ``"failures"`` (the env's failure
    modes that happened on this step, name -> bool).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, adapter: EnvAdapter, reward: ir.Reward, seed: int | None = None) -> None:
        self._adapter = adapter
        self._batch = adapter.make(reward, 1, np.random.default_rng(seed), autoreset=False)
        self.observation_space = self._batch.single_observation_space
        self.action_space = self._batch.single_action_space
        self._running = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        obs, _ = self._batch.reset(seed=seed, options=options)
        self._running = True
        return obs[0], {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._running:
            raise RuntimeError("the episode has ended (or never started): call reset()")
        obs, reward, terminated, truncated, info = self._batch.step(np.array([int(action)]))
        mine = {k: v[0] if isinstance(v, np.ndarray) and v.shape[:1] == (1,) else v for k, v in info.items()}
        mine["is_success"] = bool(self._adapter.success(info, terminated)[0])
        mine["failures"] = {name: bool(flags[0]) for name, flags in self._adapter.failures(info).items()}
        self._running = not (terminated[0] or truncated[0])
        return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), mine

    def close(self) -> None:
        self._batch.close()


@dataclass(frozen=True)
class Episode:
    """One episode `run_episode` played."""

    total_reward: float
    length: int
    """Steps taken."""
    terminated: bool
    truncated: bool
    """By the env's own limit, or by ``max_steps``."""
    success: bool | None
    """The last step's ``info["is_success"]`` where the env reports one (`StudyEnv` does), else None."""
    actions: np.ndarray
    """``(length,)`` int64: the actions taken."""
    flips: int = 0
    """Decisions the attack changed (the action on the attacked observation differs from the clean one)."""


def run_episode(env: gymnasium.Env, policy: LoadedPolicy, *, seed: int | None = None,
                attack: Callable[[Callable[[Tensor], Tensor], Tensor], Tensor] | None = None,
                target: Callable[[Tensor], Tensor] | None = None, max_steps: int | None = None) -> Episode:
    """Play one episode of ``env`` (a single gymnasium `Env` emitting what ``policy`` takes, such as
    ``policy.make_env()``) with ``policy``'s greedy decisions.

    With an ``attack`` (``attack(model, x) -> x_adv``, e.g. `runtime.attacks.make_attack`), every
    observation is perturbed before the policy sees it, as in the study: the attack differentiates
    ``target`` (default ``policy.logits``: the adaptive ``target = self``; pass another loaded policy's
    ``logits``, e.g. the main policy's, for the paper's ``target = main``); the env moves on the true state.
    """
    if isinstance(env, VectorEnv):
        raise TypeError("run_episode plays a single gymnasium Env; for a batch use runtime.study.episodes.run_episodes"
                        "(policy.decider, env, ...), which the study evaluates with")
    obs, info = env.reset(seed=seed)
    total, steps, flips, actions = 0.0, 0, 0, []
    terminated = truncated = False
    success = info.get("is_success")
    while not (terminated or truncated):
        try:
            x = policy.unit(obs)
        except ValueError as e:
            raise ValueError(f"{e}: this env's observations do not fit the policy (policy.make_env() gives the "
                             "study's env)") from None
        if attack is None:
            action = int(policy.act(x)[0])
        else:
            action = int(policy.act(attack(target or policy.logits, x))[0])
            flips += int(action != int(policy.act(x)[0]))
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        steps += 1
        actions.append(action)
        success = info.get("is_success", success)
        if max_steps is not None and steps >= max_steps and not terminated:
            truncated = True
    return Episode(total_reward=total, length=steps, terminated=bool(terminated), truncated=bool(truncated),
                   success=None if success is None else bool(success), actions=np.asarray(actions, np.int64),
                   flips=flips)


__all__ = ["Episode", "LoadedPolicy", "MissingArtifactError", "PolicyRef", "RunDirError", "StudyEnv",
           "UnknownPolicyError", "list_policies", "load_policy", "run_episode"]
