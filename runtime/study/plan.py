"""Stage 0 of a study: what to run, decided once from the program, the budget and the command line."""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import platform
import re
import subprocess
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import gymnasium
import numpy as np
import torch

from kprlang import ir, registry
from runtime.study.budgets import FAMILIES, Budget
from runtime.envs import ADAPTERS, EnvAdapter, to_unit_float
from runtime.errors import RunError
from runtime.envs.user import UserEnvAdapter, budget_family
from runtime.exec.local import LOCAL
from runtime.exec.executor import Executor
from runtime.attacks import PROTOCOLS, AttackSettings
from runtime.results import RunSource
from runtime.exec.store import ArtifactStore, derive_seed, stable_hash
from runtime.exec.usercode import DEFAULT_CALL_TIMEOUT, MAX_CALL_TIMEOUT

log = logging.getLogger("kprc.study")

MAX_EPISODES = 10_000_000
"""Evaluation episodes per cell beyond which a run is refused before it trains anything."""

MAX_SEED = 2**31 - 2
MAX_SEEDS = 100
"""Study seeds a run may hold (each is a whole replicate: every policy, fusion model and cell)."""





@dataclass(frozen=True)
class StudyPlan:
    """Everything the stages share: read-only once made."""

    program: ir.Program
    budget: Budget
    seed: int
    """The seed of the replicate the stages are computing (`at`)."""
    seeds: tuple[int, ...]
    """Every replicate of the study, in order; artifacts are keyed by seed, so runs whose seeds overlap
    share them."""
    run_dir: Path
    store: ArtifactStore
    device: str
    adapter: EnvAdapter
    n_eval: int
    """Evaluation episodes per (method, condition)."""
    levels: tuple[ir.RuleSet, ...]
    """The knowledge levels, loosest first, a sampled level as its draws (`ir.RuleSet.drawn`)."""
    aux_names: tuple[str, ...]
    """The auxiliary tasks any level uses, in declaration order."""
    executor: Executor = LOCAL
    """Where every parallel job of the run goes (`runtime.exec.executor.Executor`: `runtime.exec.local.LOCAL` or `runtime.exec.ray_cluster.RayCluster`)."""
    call_timeout: float | None = DEFAULT_CALL_TIMEOUT
    """The seconds each call of a `rule(...)` or `module(...)` policy may take (`runtime.exec.usercode`; None or
    0: no limit). Not part of any key: a run either ends with the same artifacts or stops."""

    @property
    def exp(self) -> ir.Experiment:
        return self.program.experiment

    @property
    def eval_attacks(self) -> AttackSettings:
        """The evaluation's attack settings: the file's `protocol` (`runtime.attacks.PROTOCOLS`), or, under
        a budget that cuts the attacks for time (``smoke``: fewer steps and queries), the budget's with the
        protocol's random starts. Adversarial training and the fusion data keep the budget's own."""
        protocol = PROTOCOLS[self.exp.protocol]
        if self.budget.attacks == AttackSettings():
            return protocol
        return dataclasses.replace(self.budget.attacks, pgd_restarts=protocol.pgd_restarts)

    @property
    def import_paths(self) -> list[str]:
        """Where `rule(...)` modules are imported from: the .kpr file's folder."""
        return [str(self.program.path.resolve().parent)]

    def at(self, seed: int) -> StudyPlan:
        """The plan of the replicate ``seed``."""
        return dataclasses.replace(self, seed=seed)

    def seed_of(self, *names: object) -> int:
        """The seed of one artifact: a pure function of the study's seed and the artifact's names."""
        return derive_seed(self.seed, *names)

    def notes(self) -> list[str]:
        """What the run does differently from what the file says, for the run log and the console."""
        exp = self.exp
        notes = self.adapter.notes()  # a user env: what gymnasium's check_env says of it
        if exp.episodes is not None and self.n_eval != exp.episodes:
            notes.append(f"{self.n_eval} evaluation episodes per cell (budget {self.budget.name} or --episodes), "
                         f"not the file's `episodes = {exp.episodes}`")
        return notes

    def probe(self) -> np.ndarray:
        """8 real observations ``(8, *obs_shape)`` float32 in [0, 1], to check policies on: the first of 8
        episodes of one env (made once, and closed: an Atari env takes 0.2 s to make, and `load_policy`
        binds every policy again for each method it loads)."""
        env = self.adapter.make(self.program.main.reward, 1, self.seed_of("probe"), autoreset=False)
        try:
            obs = np.concatenate([env.reset(seed=self.seed_of("probe", i))[0] for i in range(8)])
            return to_unit_float(obs, env.single_observation_space).numpy()
        finally:
            env.close()


def run_source(plan: StudyPlan) -> RunSource:
    """The record of what the run is made from (`Results.source`), taken when it starts."""
    path = plan.program.path
    try:
        digest: str | None = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:  # a program compiled from text under a name that is no file
        digest = None
    return RunSource(program=str(path.resolve()), sha256=digest, budget_key=stable_hash(plan.budget),
                     commit=code_commit())


def resolve_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise RunError(f"--device {name!r}: {e}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RunError(f"--device {name!r}: no CUDA device is available here")
    return name


SIMD_FLAG = re.compile(r"(sse\w*|ssse3|avx\w*|fma|f16c|amx\w*|neon|asimd\w*|sve\w*)")
"""The CPU flags `describe_machine` records: the vector instructions the kernels may take, which decide
how a float sum is rounded (the rest, hundreds of them, say nothing about a result)."""


def describe_machine() -> dict[str, str]:
    """The host a study ran on: CPU model and vector flags (`SIMD_FLAG`), the SIMD level torch's kernels
    use, core count, platform, Python and torch."""
    try:
        info = Path("/proc/cpuinfo").read_text().split("\n\n")[0]  # the first processor's block
    except OSError:
        info = ""
    fields = {key.strip(): value.strip() for key, _, value in (line.partition(":") for line in info.splitlines())}
    cpu = fields.get("model name") or platform.processor() or platform.machine()
    flags = " ".join(sorted(f for f in fields.get("flags", fields.get("Features", "")).split() if SIMD_FLAG.fullmatch(f)))
    return {"cpu": cpu, "cpu_flags": flags, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cores": str(os.cpu_count()), "platform": platform.platform(), "python": platform.python_version(),
            "torch": torch.__version__}


def installed_versions() -> dict[str, str]:
    """kprlang's version and that of every distribution it requires (its extras' included) installed
    here, by name: with `code_commit`, what a figure needs to be made again (`Results.packages`)."""
    names = ["kprlang"] + [re.match(r"[A-Za-z0-9._-]+", r).group(0) for r in metadata.requires("kprlang") or ()]
    versions = {}
    for name in dict.fromkeys(n.lower() for n in names):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return dict(sorted(versions.items()))


def code_commit() -> str | None:
    """The commit of the git checkout kprlang runs from (``git describe --always --dirty``: a ``-dirty``
    suffix where tracked files differ from it); None where it runs from no checkout (an installed wheel)."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        done = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty", "--abbrev=40"],
                              capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() or None if done.returncode == 0 else None


def _preset(family: str, name: str, env: str, at: str) -> Budget:
    """The budget ``name`` of an env family; a RunError naming the env's presets where it has none so named."""
    presets = FAMILIES[family]
    if name not in presets:
        raise RunError(f"{at}: budget {name!r} is not a preset of env {env} ({family} envs: "
                       f"{', '.join(presets)}); {name!r} is for {', '.join(registry.BUDGET_FAMILIES.get(name, ()))} envs")
    return presets[name]


def _adapter(program: ir.Program, budget: str | Budget) -> tuple[EnvAdapter, Budget]:
    """The adapter of the program's env, checked against the gymnasium registry (the id in the file is
    the one that runs: `kprc check` already refuses another, E116), with the budget's episode cap; and the
    budget (a name: the preset of the adapter's family)."""
    env = program.env
    at = f"{program.path}:{env.span.line}:{env.span.col}"
    if env.vocab is not None:  # a user env, declared in the file or by a package (`runtime.envs.user`)
        b = budget if isinstance(budget, Budget) else _preset(budget_family(env.vocab), budget, env.name, at)
        params = dict(env.params)
        params.update({name: min(int(params[name]), cap) for name, cap in b.env_caps.items() if name in params})
        return UserEnvAdapter.for_program(program, params), b
    if env.name not in ADAPTERS:
        runnable = ", ".join(registry.runnable_envs())
        raise RunError(f"{at}: env {env.name}: `kprc run` trains and evaluates {runnable} so far; the "
                       f"{env.name} adapter is not built yet (`kprc check` and `kprc graph` cover it)")
    cls = ADAPTERS[env.name]
    b = budget if isinstance(budget, Budget) else _preset(cls.budget_family, budget, env.name, at)
    params = dict(env.params)
    params.update({name: min(int(params[name]), cap) for name, cap in b.env_caps.items() if name in params})
    adapter = cls(params)
    if env.gym_id != adapter.gym_id:
        raise RunError(f"{at}: env {env.name} runs {adapter.gym_id!r}, not {env.gym_id!r}")
    spec = gymnasium.spec(adapter.gym_id)
    if spec.entry_point != adapter.entry_point:
        raise RunError(f"{at}: {adapter.gym_id!r} is registered to {spec.entry_point!r}, not to this runtime's "
                       f"{adapter.entry_point!r}")
    return adapter, b


def study_seeds(exp: ir.Experiment, budget: Budget, seed: int | None, seeds: tuple[int, ...] | None) -> tuple[int, ...]:
    """The replicates: ``--seeds``, else the file's ``seeds``, else the budget's count from ``--seed`` (else
    the file's ``seed``) on."""
    if seeds:
        if len(set(seeds)) != len(seeds):
            raise RunError(f"--seeds lists a seed twice: {','.join(map(str, seeds))}")
        if len(seeds) > MAX_SEEDS:
            raise RunError(f"--seeds: at most {MAX_SEEDS} seeds, got {len(seeds)}")
        chosen = tuple(seeds)
    elif exp.seeds and seed is None:
        chosen = exp.seeds
    else:
        first = exp.seed if seed is None else seed
        chosen = tuple(range(first, first + budget.seeds))
    for s in chosen:
        if not 0 <= s <= MAX_SEED:
            raise RunError(f"seeds must be in [0, {MAX_SEED}], got {s}")
    return chosen


def default_run_dir(program: ir.Program, budget: str) -> Path:
    """Where `kprc run` writes without ``--out``: ``runs/<file stem>-<budget>``."""
    return Path("runs") / f"{program.path.stem}-{budget}"


def make_plan(program: ir.Program, *, out: str | Path | None = None, budget: str | Budget | None = None,
              seed: int | None = None, device: str = "cpu", episodes: int | None = None,
              seeds: tuple[int, ...] | None = None, executor: Executor = LOCAL,
              call_timeout: float | None = DEFAULT_CALL_TIMEOUT) -> StudyPlan:
    """The checked plan of the study ``program`` describes: its budget (``budget``, else the file's,
    else ``cpu``), seeds (``seeds``; else the file's list; else the budget's count from ``seed``), run
    directory (``out``, else `default_run_dir`), resolved ``device`` (``auto``: cuda where present),
    evaluation episodes a cell (``episodes`` overrides), knowledge levels and executor. Writes nothing; a
    bad value is a `RunError` naming it."""
    exp = program.experiment
    adapter, b = _adapter(program, budget or exp.budget)
    if seed is not None and not 0 <= seed <= MAX_SEED:
        raise RunError(f"--seed must be in [0, {MAX_SEED}], got {seed}")
    chosen = study_seeds(exp, b, seed, seeds)
    if episodes is not None and not 1 <= episodes <= MAX_EPISODES:
        raise RunError(f"--episodes must be in [1, {MAX_EPISODES}], got {episodes}")
    if call_timeout is not None and not 0 <= call_timeout <= MAX_CALL_TIMEOUT:
        raise RunError(f"--call-timeout must be in [0, {MAX_CALL_TIMEOUT}] seconds (0: no limit), got {call_timeout}")
    levels = tuple(d for name in exp.levels for d in program.rule_sets[name].drawn())
    if not levels:
        raise RunError(f"{program.path}: no rule set to evaluate: declare `rules NAME {{ ... }}`")
    n_eval = episodes or b.eval_episodes or exp.episodes or program.env.vocabulary.paper_episodes
    run_dir = Path(out) if out is not None else default_run_dir(program, b.name)
    if executor.remote:  # a job writes its policy there: the same path on every node
        run_dir = run_dir.resolve()
    resolved = resolve_device(device)
    aux_names = tuple(t for t in program.tasks if any(t in rs.tasks for rs in levels))
    return StudyPlan(program=program, budget=b, seed=chosen[0], seeds=chosen, run_dir=run_dir, store=ArtifactStore(run_dir),
                     device=resolved, adapter=adapter, n_eval=n_eval, levels=levels,
                     aux_names=aux_names, executor=executor.for_device(resolved),
                     call_timeout=call_timeout)
