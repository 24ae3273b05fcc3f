"""A user's own gymnasium environment in the study: the generic adapter of an env whose vocabulary comes
from outside the package (a .kpr file's `env` declaration, or a `kprlang.environments` entry point).

Making it. ``entry = "module:Class"``: ``Class(**settings)``, the module imported from the .kpr file's
folder (then the installed packages), as `rule(...)` modules are; otherwise ``gymnasium.make(id,
**settings)``, the id registered by the user's package (imported first when the id is
``"package.module:Id-v0"``, gymnasium's own convention). A ``max_episode_steps`` setting caps the episode
(gymnasium's TimeLimit; a budget may lower it); without one an entry class's episodes are capped at
`DEFAULT_MAX_STEPS`.

The events convention. On every step the env's ``info["events"]`` lists what happened on the step, each
occurrence a dict::

    info["events"] = [{"name": "pole_upright"},                          # a flag event
                      {"name": "cart_in", "args": {"zone": "center"}},     # with its arguments, all of them
                      {"name": "speed", "args": {"n": 3}, "value": 0.7}]   # a value event: its magnitude

An empty list when nothing happened (an event not listed is 0 on that step). ``args`` holds every
argument the event declares (a reward term names a subset, and matches the occurrences that agree on
it); ``value`` is a value event's magnitude (required there; a flag's is 1, and may be given as 1, 0,
True or False). The reward of a task ``sum_i coef_i * event_i(args_i) + c`` on a step is then ``c`` plus,
per term, its coefficient times the summed values of the occurrences it matches (`runtime.envs.rewards`). The
env's own reward is ignored. A report that breaks the convention (no ``info["events"]``, an undeclared
event or argument, a missing argument, a value of the wrong type or outside the declared ones, a flag
with a magnitude) stops the run with an `EnvReportError` naming the env, the event and the step.

Faults. What the env's ``reset`` and ``step`` raise, a ``reset`` that returns no ``(obs, info)`` pair, an
info that is no dict, and an observation that is not an array of the observation space's shape, holds no
numbers or holds a NaN or an infinity stop the run the same way, when first seen: the message names the
.kpr file's env declaration, the env and its entry, the value, and where (the batch step, the instance,
its reset or episode step). They cost a shape, a dtype and a finiteness test of each observation
(`UserEnvAdapter.observe`), where it enters the batch.

Observations. The study's networks, state encoder and attacks work on observations in [0, 1] (an
attack's eps is in those units). An integer Box (image frames) is stored as it is and divided by its
upper bound at the network (`runtime.envs.base.to_unit_float`); a float Box is mapped into [0, 1] here,
per dimension: affinely where the env's bounds are finite, by the logistic function where they are not
(`to_unit_box`).

`check_env` runs gymnasium's checker on one instance once per run; what it says goes to the run log.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import re
import sys
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, VectorEnv

from kprlang import ir
from kprlang.vocab import EnvVocab, EventSig
from runtime.envs.base import EnvAdapter
from runtime.errors import EnvReportError
from runtime.envs.rewards import CompiledReward, compile_reward
from runtime.exec.usercode import raised_at

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
"""The colour codes gymnasium's logger wraps its warnings in."""

DEFAULT_MAX_STEPS = 1000
"""The episode cap of an entry class that sets none (no ``max_episode_steps`` setting, no spec)."""

Occurrence = tuple[str, dict[str, Any], float]
"""One event of one step, checked: its name, its arguments, its value."""

_RETURNS = {"reset": ("observation", "info"), "step": ("observation", "reward", "terminated", "truncated", "info")}
"""What gymnasium's ``reset`` and ``step`` return."""


def unit_box_affine(space: spaces.Box) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where `to_unit_box` maps the components of ``space`` affinely (both bounds finite, ``high > low``;
    the logistic function elsewhere), and there their ``low`` and ``high - low`` (0 and 1 elsewhere),
    float64: what `runtime.policy.foreign.Preprocess` inverts for a policy trained on the raw observations."""
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    finite = np.isfinite(low) & np.isfinite(high) & (high > low)
    return finite, np.where(finite, low, 0.0), np.where(finite, high - low, 1.0)


def to_unit_box(obs: np.ndarray, space: spaces.Box) -> np.ndarray:
    """A float observation of ``space`` in [0, 1] (float32): ``(x - low) / (high - low)`` where both
    bounds are finite, ``1 / (1 + exp(-x))`` where they are not (`unit_box_affine`)."""
    finite, low, span = unit_box_affine(space)
    x = np.asarray(obs, np.float64)
    affine = (x - low) / span
    logistic = 0.5 * (1.0 + np.tanh(0.5 * x))  # 1 / (1 + exp(-x)), without overflow
    return np.clip(np.where(finite, affine, logistic), 0.0, 1.0).astype(np.float32)


def unit_space(space: spaces.Box) -> spaces.Box:
    """What the study stores of ``space``: itself for an integer Box, [0, 1] float32 for a float one."""
    if np.issubdtype(space.dtype, np.integer):
        return space
    return spaces.Box(0.0, 1.0, shape=space.shape, dtype=np.float32)


def budget_family(v: EnvVocab) -> str:
    """The `runtime.study.budgets.FAMILIES` key that sizes a user env's studies, by its observation kind."""
    return {"vector": "vector", "grid": "gridworld", "image": "foodcourt"}[v.observation or "vector"]


def parse_events(info: Mapping[str, Any], vocab: EnvVocab, where: str) -> list[Occurrence]:
    """One env's ``info["events"]`` on one step, checked against ``vocab``; ``where`` says which step of
    which env for the error (`EnvReportError`)."""
    if "events" not in info:
        raise EnvReportError(f"env {vocab.name}, {where}: info has no 'events' (keys: {', '.join(map(str, info)) or 'none'}); "
                             "report each step's events as info['events'] = [{'name': ..., 'args': {...}}, ...], "
                             "[] when none happened")
    reported = info["events"]
    if not isinstance(reported, (list, tuple)):
        raise EnvReportError(f"env {vocab.name}, {where}: info['events'] is a {type(reported).__name__}, not a list "
                             "of {'name': ..., 'args': {...}} dicts")
    out: list[Occurrence] = []
    for item in reported:
        if not isinstance(item, Mapping) or not isinstance(item.get("name"), str):
            raise EnvReportError(f"env {vocab.name}, {where}: info['events'] holds {item!r}, not a dict with a 'name'")
        name = item["name"]
        sig = vocab.event(name)
        if sig is None:
            raise EnvReportError(f"env {vocab.name}, {where}: info['events'] reports event '{name}', which the "
                                 f"declaration does not list (it declares {', '.join(e.name for e in vocab.events)})")
        unknown = set(item) - {"name", "args", "value"}
        if unknown:
            raise EnvReportError(f"env {vocab.name}, {where}: event '{name}' has key(s) {', '.join(sorted(unknown))}; "
                                 "an occurrence holds 'name', 'args' and 'value' only")
        out.append((name, _checked_args(item.get("args") or {}, sig, vocab, where), _checked_value(item, sig, vocab, where)))
    return out


def _checked_args(args: Any, sig: EventSig, vocab: EnvVocab, where: str) -> dict[str, Any]:
    at = f"env {vocab.name}, {where}: event '{sig.name}'"
    if not isinstance(args, Mapping):
        raise EnvReportError(f"{at} has args {args!r}, not a dict")
    declared = {a.name for a in sig.args}
    extra = set(args) - declared
    if extra:
        raise EnvReportError(f"{at} reports argument(s) {', '.join(sorted(map(str, extra)))}, which it does not declare "
                             f"(it declares {', '.join(sorted(declared)) or 'none'})")
    missing = declared - set(args)
    if missing:
        raise EnvReportError(f"{at} lacks argument(s) {', '.join(sorted(missing))}: every occurrence gives all "
                             "its declared arguments")
    out: dict[str, Any] = {}
    for spec in sig.args:
        v = args[spec.name]
        if isinstance(v, np.generic):
            v = v.item()
        ok = (isinstance(v, int) and not isinstance(v, bool)) if spec.type == "int" else isinstance(v, str)
        if not ok:
            raise EnvReportError(f"{at}: argument '{spec.name}' is {v!r}, not a{'n int' if spec.type == 'int' else ' str'}")
        if not spec.any_value and v not in spec.values:
            raise EnvReportError(f"{at}: argument '{spec.name}' is {v!r}, not one of the declared "
                                 f"{', '.join(map(str, spec.values))}")
        out[spec.name] = v
    return out


def _checked_value(item: Mapping[str, Any], sig: EventSig, vocab: EnvVocab, where: str) -> float:
    at = f"env {vocab.name}, {where}: event '{sig.name}'"
    if "value" not in item:
        if sig.kind == "value":
            raise EnvReportError(f"{at} is a value event and gives no 'value'")
        return 1.0
    v = item["value"]
    if isinstance(v, np.generic):
        v = v.item()
    if not isinstance(v, (int, float)) or not np.isfinite(v):
        raise EnvReportError(f"{at} has value {v!r}, not a finite number")
    if sig.kind == "flag" and v not in (0, 1):
        raise EnvReportError(f"{at} is a flag and has value {v!r}: a flag is 1 (or 0); declare it `event "
                             f"{sig.name}: value` for a magnitude")
    return float(v)


def _show(value: Any) -> str:
    """``value`` for a message, on one line, long arrays elided."""
    text = np.array2string(value, threshold=12, edgeitems=3) if isinstance(value, np.ndarray) else repr(value)
    text = " ".join(text.split())
    return text if len(text) <= 200 else text[:200] + "..."


def _reader(name: str):
    """The reward reader of event ``name`` over a step's checked occurrences, one list per env."""
    def value(report: Sequence[list[Occurrence]], **args: Any) -> np.ndarray:
        return np.array([sum(v for n, a, v in occ if n == name and all(a.get(k) == x for k, x in args.items()))
                         for occ in report], np.float32)
    return value


def compile_user_reward(reward: ir.Reward, vocab: EnvVocab) -> CompiledReward:
    """``reward`` over the events of ``vocab``, read from checked occurrences."""
    return compile_reward(reward, {e.name: _reader(e.name) for e in vocab.events})


class UserEnvBatch(VectorEnv):
    """``num_envs`` instances of a user env stepped in turn, with the study's conventions: same-step
    autoreset (``info["final_obs"]``) or, with ``autoreset=False``, ended episodes kept done (`done`),
    their actions ignored and their reward 0. The reward is the task's, from ``info["events"]``;
    ``info["event_reward"]`` is its event part."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, adapter: UserEnvAdapter, reward: ir.Reward, num_envs: int, seed: int | np.random.Generator,
                 autoreset: bool = True) -> None:
        self.adapter, self.num_envs, self.autoreset = adapter, num_envs, autoreset
        self.vocab = adapter.vocab
        self.reward_fn = compile_user_reward(reward, self.vocab)
        self.envs = [adapter.make_one() for _ in range(num_envs)]
        self.rng = np.random.default_rng(seed)
        self.single_observation_space = adapter.observation_space
        self.single_action_space = spaces.Discrete(adapter.n_actions)
        shape = self.single_observation_space.shape
        single = self.single_observation_space
        self.observation_space = spaces.Box(np.broadcast_to(single.low, (num_envs, *shape)),
                                            np.broadcast_to(single.high, (num_envs, *shape)), dtype=single.dtype)
        self.action_space = spaces.MultiDiscrete(np.full(num_envs, adapter.n_actions))
        self.done = np.zeros(num_envs, bool)
        """With autoreset=False: which episodes have ended."""
        self.t = np.zeros(num_envs, np.int64)
        self.steps = 0
        """Batch steps taken (for error messages)."""
        self._obs = np.zeros((num_envs, *shape), self.single_observation_space.dtype)


    def _seed(self) -> int:
        """The seed of the next episode's reset."""
        return int(self.rng.integers(2**31 - 1))

    def _call(self, method: str, i: int, where: str, *args: Any, **kwargs: Any) -> tuple:
        """Instance ``i``'s ``method`` (``reset`` or ``step``) called: its result, a tuple of the gymnasium
        API's length; whatever it raises, or another result, is an `EnvReportError` at ``where``."""
        try:
            out = getattr(self.envs[i], method)(*args, **kwargs)
        except KeyboardInterrupt:
            raise
        except BaseException as e:  # noqa: BLE001 - the user's code, SystemExit included: report, do not crash
            raise self.adapter.fault(where, f"{method} of {self.adapter.entry_point} raised {type(e).__name__}: "
                                     f"{e} (at {raised_at(e)})") from None
        names = _RETURNS[method]
        if not isinstance(out, tuple) or len(out) != len(names):
            raise self.adapter.fault(where, f"{method} of {self.adapter.entry_point} returned {_show(out)}, not a "
                                     f"tuple ({', '.join(names)})")
        return out

    def _start(self, i: int) -> None:
        """Begin a new episode in instance ``i``."""
        where = f"batch step {self.steps}, env {i}, reset"
        obs, _ = self._call("reset", i, where, seed=self._seed())
        self._obs[i] = self.adapter.observe(obs, where, "reset")
        self.t[i] = 0
        self.done[i] = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start every episode (each instance reset with a seed drawn from the batch's generator, renewed
        from ``seed`` when given); returns the stored observations and an empty info."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        for i in range(self.num_envs):
            self._start(i)
        return self._obs.copy(), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every live instance with its action; each one's ``info["events"]`` is checked (`parse_events`)
        and read into the task's reward; returns stored obs, reward, terminated, truncated and info (see
        the class docstring)."""
        n = self.num_envs
        self.steps += 1
        report: list[list[Occurrence]] = [[] for _ in range(n)]
        terminated, truncated = np.zeros(n, bool), np.zeros(n, bool)
        for i in range(n):
            if self.done[i]:
                continue
            self.t[i] += 1
            where = f"batch step {self.steps}, env {i}, episode step {self.t[i]}"
            obs, _, term, trunc, info = self._call("step", i, where, int(actions[i]))
            self._obs[i] = self.adapter.observe(obs, where, "step")
            if not isinstance(info, Mapping):
                raise self.adapter.fault(where, f"step of {self.adapter.entry_point} returned info {_show(info)}, "
                                         "not a dict")
            try:
                report[i] = parse_events(info, self.vocab, where)
            except EnvReportError as e:
                raise self.adapter.fault(None, str(e)) from None
            terminated[i], truncated[i] = bool(term), bool(trunc) and not term
        live = ~self.done
        event_reward = np.where(live, self.reward_fn(report) - self.reward_fn.constant, 0.0).astype(np.float32)
        reward = np.where(live, event_reward + self.reward_fn.constant, 0.0).astype(np.float32)
        info: dict[str, Any] = {"event_reward": event_reward}
        ended = terminated | truncated
        if self.autoreset:
            info["final_obs"] = self._obs.copy()
            for i in np.flatnonzero(ended):
                self._start(int(i))
        else:
            self.done |= ended
        return self._obs.copy(), reward, terminated, truncated, info

    def close(self, **kwargs: Any) -> None:
        for e in self.envs:
            e.close()


class UserEnvAdapter(EnvAdapter):
    """The adapter of one user env. Unlike a built-in adapter its vocabulary is per program, so it is an
    instance attribute (`for_program`); instances pickle, for the study's worker processes."""

    has_success = False

    def __init__(self, params: dict[str, Any], vocab: EnvVocab, base_dir: Path, declared_at: str | None = None) -> None:
        super().__init__(params)
        self.vocab = vocab  # type: ignore[misc]  # per instance here, a ClassVar of the built-in adapters
        self.base_dir = base_dir
        """Where an ``entry`` module is looked for first: the .kpr file's folder."""
        self.declared_at = declared_at
        """``file:line:col`` of the env in the .kpr file, for messages (not part of any key)."""
        kind = vocab.observation or "vector"
        self.entry_point = vocab.entry or vocab.gym_id  # type: ignore[misc]
        self.state_encoder = "conv" if kind == "image" else "mlp"  # type: ignore[misc]
        self.budget_family = budget_family(vocab)  # type: ignore[misc]
        self._space: spaces.Box | None = None
        self._steps = DEFAULT_MAX_STEPS
        self._notes: list[str] | None = None

    @classmethod
    def for_program(cls, program: ir.Program, params: dict[str, Any] | None = None) -> UserEnvAdapter:
        """The adapter of the program's env (a user env: ``program.env.vocab`` is set), with ``params``
        (default: the env's checked settings)."""
        v = program.env.vocab
        if v is None:
            raise EnvReportError(f"env {program.env.name} is built in, not a user env")
        span = program.env.span
        return cls(dict(program.env.params if params is None else params), v, program.path.resolve().parent,
                   f"{program.path}:{span.line}:{span.col}")

    def make_one(self) -> gymnasium.Env:
        """One instance (see the module docstring); `EnvReportError` when it cannot be made."""
        v, params = self.vocab, dict(self.params)
        cap = params.pop("max_episode_steps", None)
        try:
            if v.entry:
                module, _, name = v.entry.partition(":")
                self._on_path()
                env_cls = getattr(importlib.import_module(module), name)
                env = env_cls(**params)
                spec_steps = env.spec.max_episode_steps if env.spec is not None else None
                steps = int(cap) if cap is not None else int(spec_steps or DEFAULT_MAX_STEPS)
                env = gymnasium.wrappers.TimeLimit(env, steps)
            else:
                env = gymnasium.make(v.gym_id, **params, **({"max_episode_steps": int(cap)} if cap is not None else {}))
                steps = int(env.spec.max_episode_steps or DEFAULT_MAX_STEPS) if env.spec is not None else DEFAULT_MAX_STEPS
                if env.spec is None or env.spec.max_episode_steps is None:
                    env = gymnasium.wrappers.TimeLimit(env, steps)
        except Exception as e:  # noqa: BLE001 - the user's code: whatever it raises is reported
            raise EnvReportError(f"env {v.name}: cannot make {v.entry or repr(v.gym_id)} with {params or 'no settings'}: "
                                 f"{type(e).__name__}: {e}") from None
        if not isinstance(env.action_space, spaces.Discrete) or int(env.action_space.n) != v.n_actions:
            raise EnvReportError(f"env {v.name}: its action space is {env.action_space}, the declaration says "
                                 f"{v.n_actions} discrete actions")
        if not isinstance(env.observation_space, spaces.Box):
            raise EnvReportError(f"env {v.name}: its observation space is {env.observation_space}, not a Box")
        self._steps = steps
        return env

    @property
    def gym_id(self) -> str:
        return self.vocab.gym_id

    @property
    def native_observation_space(self) -> spaces.Box:
        """The env's own observation space."""
        if self._space is None:
            env = self.make_one()
            self._space = env.observation_space
            env.close()
        return self._space

    @property
    def observation_space(self) -> spaces.Box:
        """What the study stores (`unit_space`: a float Box mapped into [0, 1])."""
        return unit_space(self.native_observation_space)

    def from_native(self, obs: np.ndarray) -> np.ndarray:
        """A float observation (or batch) mapped into [0, 1] (`to_unit_box`); integer ones as they are."""
        native = self.native_observation_space
        return obs if np.issubdtype(native.dtype, np.integer) else to_unit_box(obs, native)

    def fault(self, where: str | None, what: str) -> EnvReportError:
        """The error of a fault of the env: ``what``, at ``where`` (None: ``what`` names the env and the
        step already), after the env's position in the .kpr file."""
        text = what if where is None else f"env {self.vocab.name}, {where}: {what}"
        return EnvReportError(text if self.declared_at is None else f"{self.declared_at}: {text}")

    def observe(self, obs: Any, where: str, method: str) -> np.ndarray:
        """An observation ``method`` (``reset`` or ``step``) of the env returned, checked (an array of the
        observation space's shape, of numbers, finite: else an `EnvReportError` at ``where`` naming it)
        and stored (`from_native`)."""
        said = f"{method} of {self.entry_point} returned the observation"
        try:
            x = np.asarray(obs)
        except (ValueError, TypeError) as e:  # a ragged sequence
            raise self.fault(where, f"{said} {_show(obs)}, not an array ({e})") from None
        shape = self.native_observation_space.shape
        if x.dtype.kind not in "biuf":
            raise self.fault(where, f"{said} {_show(x)} of dtype {x.dtype}, not numbers")
        if x.shape != shape:
            raise self.fault(where, f"{said} {_show(x)} of shape {x.shape}; its observation space's is {shape}")
        if x.dtype.kind == "f" and not np.isfinite(x).all():
            at = tuple(int(j) for j in np.argwhere(~np.isfinite(x))[0])
            raise self.fault(where, f"{said} {_show(x)}, not finite ({x[at]} at index {at})")
        return self.from_native(x)

    @property
    def max_episode_steps(self) -> int:
        _ = self.observation_space
        return self._steps

    def make(self, reward: ir.Reward, num_envs: int, seed: int | np.random.Generator, autoreset: bool = True) -> UserEnvBatch:
        return UserEnvBatch(self, reward, num_envs, seed, autoreset)

    def success(self, info: dict[str, Any], terminated: np.ndarray) -> np.ndarray:
        return np.zeros(len(terminated), bool)

    def _on_path(self) -> None:
        """The .kpr file's folder on ``sys.path`` (first), where an ``entry`` module is looked for."""
        folder = str(self.base_dir)
        if folder not in sys.path:
            sys.path.insert(0, folder)

    def entry_digest(self) -> str | None:
        """The SHA-256 of the source file of the module that makes the env: the ``entry`` module, or for
        a gymnasium id the module of its registered entry point (None when that has no source file, or
        the id is not registered: `make_one` reports it). An edit of the user's env then retrains what
        depends on it."""
        if self.vocab.entry:
            self._on_path()
            module = self.vocab.entry.partition(":")[0]
        else:
            try:
                entry = gymnasium.spec(self.gym_id).entry_point
            except gymnasium.error.Error:
                return None
            module = entry.partition(":")[0] if isinstance(entry, str) else getattr(entry, "__module__", None)
            if not module:
                return None
        try:
            spec = importlib.util.find_spec(module)
        except (ImportError, ValueError):
            return None
        origin = Path(spec.origin) if spec is not None and spec.origin else None
        return hashlib.sha256(origin.read_bytes()).hexdigest() if origin is not None and origin.is_file() else None

    def cache_key(self) -> dict[str, Any]:
        """The built-in key, plus the vocabulary but its descriptions, and the env module's digest
        (`entry_digest`). A description changes no result, and a declared env's names the path the .kpr
        file was compiled from as it was spelled (``declared in examples/x.kpr``): with it, the same file
        run from another folder, or loaded by `runtime.api.load_policy` (which compiles the absolute
        path the run recorded), had other keys and found nothing of the run."""
        described = {"__all__": {"doc"}}
        vocab = self.vocab.model_dump(mode="json", exclude={"doc": True, "events": described, "params": described})
        return {**super().cache_key(), "vocab": vocab, "entry_source": self.entry_digest()}

    def notes(self) -> list[str]:
        """What `check_env` says, computed once."""
        if self._notes is None:
            self._notes = self.check_env()
        return list(self._notes)

    def check_env(self) -> list[str]:
        """Gymnasium's `check_env` on one instance: its warnings, and the error that stopped it, as
        lines for the run log (nothing here stops the run: the events convention is checked on every
        step anyway)."""
        env = self.make_one()
        notes: list[str] = []
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                check_env(env.unwrapped, skip_render_check=True)
            except Exception as e:  # noqa: BLE001 - the checker's verdict on the user's env, reported
                notes.append(f"env {self.vocab.name}: gymnasium check_env error: {type(e).__name__}: {e}")
        env.close()
        seen: set[str] = set()
        for w in caught:
            text = _ANSI.sub("", str(w.message)).strip().removeprefix("WARN: ")
            if text not in seen:
                seen.add(text)
                notes.append(f"env {self.vocab.name}: gymnasium check_env warning: {text}")
        return notes
