"""Stage 5: every method benign and under every attack, eps and target, on the same seeded episodes;
jobs in parallel processes, each cell's result stored as soon as its job is done.

A job is one cell, or several cells joined (`join_cells`): the cells of one attack and eps whose
perturbation is computed on the main policy (``target = main``, every method; and the main policy's
own cells), for the attacks that allow it (`runtime.attacks.JOINABLE`), up to `JOINED_EPISODES`
episodes. Their episodes step in lockstep and the attack runs once on all their live observations
(`runtime.study.episodes.run_joined`): measured on a 2-core CPU, a Nature CNN's forward+backward costs 1.97
ms a sample at batch 20, 1.27 at 80 and 0.76 at 160 (`benchmarks.bench_eval`). Each cell's numbers
are those it gets alone (the same draws, the same victim rows), so its key does not change.

A cell's key holds everything its numbers depend on: the method's key, the main policy's (the
victim under ``target = main``), the attack with its own settings (`AttackSettings.of`), eps, the
target actually computed, the episodes and their seed, the env and the main reward. The attack's
generator is seeded by (attack, eps) alone, so every method meets the same random draws where its
inputs agree.

A learned adversary's cell (`runtime.attacks.LEARNED`) first needs its director, trained against that
cell's victim (the method, deployed; the perturbation computed on the main policy or on the method's
own path, as the target says) by `runtime.learn.attacker.train_attacker` with the budget's ``attacker``
preset, in the cell's job: stored as an artifact of its own (``attacks/director-<key>.pt``, its resume
file beside it while it trains), keyed by the cell's victim, eps, target, the directed PGD's settings and
the preset, and part of the cell's key.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from kprlang import ir
from runtime.attacks import JOINABLE, LEARNED, AttackSettings, joined, make_attack
from runtime.envs import EnvAdapter
from runtime.study.episodes import RandomDecider, run_episodes, run_joined
from runtime.exec.logs import Progress
from runtime.exec.executor import worker_context
from runtime.results import WORST, Row
from runtime.exec.store import Artifact, ArtifactStore, derive_seed
from runtime.learn.attacker import train_attacker
from runtime.learn.ppo import PPOConfig
from runtime.policy.checkpoint import checkpoint_bytes, freeze, network_from_payload, read_checkpoint
from runtime.study.models import MethodSpec
from runtime.study.plan import StudyPlan


@dataclass(frozen=True)
class EvalCell:
    """One evaluated (method, condition): ``method`` indexes the context's methods."""

    method: int
    attack: str
    eps: float
    target: str | None
    artifact: Artifact
    director: Artifact | None = None
    """A learned adversary's cell: its director (`runtime.learn.attacker`)."""


@dataclass(frozen=True)
class EvalContext:
    """What every cell of the evaluation reads (sent once per worker process)."""

    methods: list[MethodSpec]
    main: torch.nn.Module
    adapter: EnvAdapter
    reward: ir.Reward
    n_eval: int
    eval_seed: int
    seed: int
    device: str
    attacks: AttackSettings
    attacker: PPOConfig
    """The learned adversary's director preset (the budget's)."""
    store: ArtifactStore


JOINED_EPISODES = 80
"""The most episodes one joined job steps together: past it a CPU pass gains little more per sample and
a worker holds that many emulators (bench_eval at batch 160: FGSM slower than at 80)."""


def _evaluate(job: tuple[EvalCell, ...]) -> list[dict]:
    """Worker: run the evaluation episodes of the job's cells (one, or several joined: `join_cells`)."""
    ctx: EvalContext = worker_context()
    deciders = [ctx.methods[cell.method].decider for cell in job]
    first = job[0]
    perturb = None
    trained: dict = {}
    if first.attack != "none":
        director = None
        if first.attack == LEARNED:  # a job of one cell
            director, trained = _director(ctx, first)
        attackers = [make_attack(cell.attack, cell.eps, torch.Generator(device=ctx.device).manual_seed(
            derive_seed(ctx.seed, cell.attack, cell.eps)), ctx.attacks, director) for cell in job]
        if len(job) == 1:
            victim = ctx.main if first.target == "main" else deciders[0].logits
            perturb = lambda x, rows: attackers[0](victim, x)  # noqa: E731
        else:  # joined: every cell's victim is the main policy
            perturb = lambda x, rows: joined(attackers, rows)(ctx.main, x)  # noqa: E731
    envs = [ctx.adapter.make(ctx.reward, ctx.n_eval, ctx.eval_seed, autoreset=False) for _ in job]
    out = []
    for s in run_joined(deciders, envs, ctx.adapter.success, perturb, ctx.device, ctx.adapter.failures):
        top, share = s.top_action
        out.append({"mean": s.mean, "stderr": s.stderr, "success": float(s.success.mean()), "flip_rate": s.flip_rate,
                    "top_action": top, "top_action_share": round(share, 4), "returns": s.returns.tolist(), "successes": s.success.astype(float).tolist(),
                    "failures": {name: float(s.failures[name].mean()) if name in s.failures else 0.0
                                 for name in ctx.adapter.failure_modes}} | ({"attacker": trained} if trained else {}))
    return out


def _director(ctx: EvalContext, cell: EvalCell) -> tuple[nn.Module, dict]:
    """The learned adversary's director of ``cell`` and what its training reached: stored, or trained now
    (resuming a killed training from its resume file) and stored."""
    assert cell.director is not None
    payload = ctx.store.load(cell.director, read_checkpoint)
    if payload is None:
        method = ctx.methods[cell.method]
        victim = ctx.main if cell.target == "main" else method.decider.logits
        resume = cell.director.path.with_suffix(".resume")
        resume.parent.mkdir(parents=True, exist_ok=True)
        config = dataclasses.replace(ctx.attacker, seed=derive_seed(ctx.seed, LEARNED, cell.director.key))
        net, info = train_attacker(
            lambda n, rng: ctx.adapter.make(ctx.reward, n, rng), method.decider, victim, cell.eps, ctx.attacks, config,
            device=ctx.device, checkpoint=resume)
        # the director's return is the victim's negated: the victim's mean return over the last 100 episodes
        meta = {"victim_return": -info["train_return"], "seconds": round(info["seconds"], 1),
                "steps": info["global_step"], "episodes": info["episodes"]}
        cell.director.publish(checkpoint_bytes(net, info["spec"], meta))
        resume.unlink(missing_ok=True)
        payload = {"spec": info["spec"], "state_dict": net.state_dict(), "meta": meta}
    net, _, meta = network_from_payload(cell.director.path, payload)
    return freeze(net.to(ctx.device)), dict(meta or {})


def join_cells(cells: list[EvalCell], methods: list[MethodSpec], n_eval: int) -> list[tuple[EvalCell, ...]]:
    """The jobs of ``cells``: those attacked on the main policy by a `JOINABLE` attack grouped by
    (attack, eps) in chunks of at most `JOINED_EPISODES` episodes, every other cell a job of its own."""
    groups: dict[tuple[str, float], list[EvalCell]] = {}
    jobs: list[tuple[EvalCell, ...]] = []
    for cell in cells:
        on_main = cell.target == "main" or methods[cell.method].method == "main"
        if cell.attack in JOINABLE and on_main:
            groups.setdefault((cell.attack, cell.eps), []).append(cell)
        else:
            jobs.append((cell,))
    size = max(1, JOINED_EPISODES // max(1, n_eval))
    for group in groups.values():
        jobs += [tuple(group[i:i + size]) for i in range(0, len(group), size)]
    return jobs


def _read(path) -> dict:
    stats = json.loads(path.read_text())
    if not {"mean", "stderr", "success", "flip_rate", "returns", "successes"} <= stats.keys():  # a cell of
        # before the per-episode figures were kept is evaluated again
        raise ValueError(f"missing fields in {stats}")
    return stats


def evaluated_eps(plan: StudyPlan) -> list[float]:
    """The study's eps, the file's eps sweep where the budget asks for it (``full``, ``paper``) and the
    budget's own extra eps (``long``)."""
    exp = plan.exp
    return sorted({exp.eps} | set(exp.eps_sweep if plan.budget.eps_sweep else ()) | set(plan.budget.eps_also))


def evaluate(plan: StudyPlan, methods: list[MethodSpec]) -> tuple[list[Row], float, dict[str, dict]]:
    """The rows of every (method, condition), the random policy's mean return, and per learned adversary
    what its director's training reached (the victim's return in its last training episodes, seconds,
    attacker steps), named for its victim."""
    exp, program = plan.exp, plan.program
    main_key = methods[0].key
    eval_seed = plan.seed_of("eval")
    random_stats = run_episodes(RandomDecider(plan.adapter.n_actions, plan.seed_of("random")),
                                plan.adapter.make(program.main.reward, plan.n_eval, eval_seed, autoreset=False),
                                plan.adapter.success, device=plan.device)
    eps_values = evaluated_eps(plan)
    conditions = [("none", 0.0, None)] + [(a, e, t) for a in exp.attacks for e in eps_values for t in exp.targets]
    # A level below the last (figure 4 D/E) is evaluated benign and under each attack at the study's eps
    # with target = main; the last level, as every other method, under every condition (tables 1/2).
    figure4 = [c for c in conditions if c[0] == "none" or (c[1] == exp.eps and c[2] == "main")]
    last = plan.levels[-1].name
    cells: list[EvalCell] = []
    for i, m in enumerate(methods):
        for attack, eps, target in (figure4 if m.info.per_level and m.level != last else conditions):
            # The main policy's own path is the main policy: its target = self cell is its target = main one.
            computed = "main" if m.method == "main" and target == "self" else target
            settings = plan.eval_attacks.of(attack) if attack != "none" else {}
            director = None
            if attack == LEARNED:
                director = plan.store.artifact("attacks", "director", [
                    m.key, main_key, eps, computed, settings, dataclasses.asdict(plan.budget.attacker), plan.seed,
                    plan.adapter.cache_key(), str(program.main.reward), plan.device])
                settings = {**settings, "director": director.key}
            artifact = plan.store.artifact("eval", "cell", [
                m.key, main_key, attack, settings, eps, computed, plan.n_eval, eval_seed, plan.adapter.cache_key(),
                str(program.main.reward), plan.device], suffix="json")
            cells.append(EvalCell(method=i, attack=attack, eps=eps, target=target, artifact=artifact, director=director))
    stats: dict = {}
    for cell in cells:
        if cell.artifact.path not in stats:
            found = plan.store.load(cell.artifact, _read)
            if found is not None:
                stats[cell.artifact.path] = found
    todo: dict = {}
    for cell in cells:  # each file once
        if cell.artifact.path not in stats:
            todo.setdefault(cell.artifact.path, cell)

    with Progress(len(todo), "evaluating") as progress:
        def evaluated(job: tuple[EvalCell, ...], results: list[dict]) -> None:
            for cell, result in zip(job, results):
                cell.artifact.publish(json.dumps(result).encode())
                stats[cell.artifact.path] = result
                progress.update(f"{methods[cell.method].decider.name} {cell.attack} {cell.eps:g} {cell.target or ''}".strip())

        context = EvalContext(methods=methods, main=methods[0].decider.net, adapter=plan.adapter,
                              reward=program.main.reward, n_eval=plan.n_eval, eval_seed=eval_seed, seed=plan.seed,
                              device=plan.device, attacks=plan.eval_attacks, attacker=plan.budget.attacker,
                              store=plan.store)
        # Cheapest first (an attacked target = self cell of a fused method queries every member's network;
        # a learned adversary's cell trains its director first).
        jobs = join_cells(list(todo.values()), methods, plan.n_eval)
        order = sorted(jobs, key=lambda j: (j[0].attack == LEARNED, plan.eval_attacks.forwards(j[0].attack),
                                            j[0].target == "self"))
        plan.executor.run(_evaluate, order, plan.budget.train_workers if plan.device == "cpu" else 1,
                          evaluated, context, plan.import_paths)

    main_benign = stats[cells[0].artifact.path]["mean"]
    span = main_benign - random_stats.mean
    meanings = program.env.action_meanings
    rows = []
    for cell in cells:
        r, m = stats[cell.artifact.path], methods[cell.method]
        rows.append(Row(method=m.method, level=m.level, draw=m.draw, attack=cell.attack, eps=cell.eps, target=cell.target,
                        episodes=plan.n_eval, mean_return=r["mean"], stderr=r["stderr"],
                        success_rate=r["success"] if plan.adapter.has_success else None,
                        normalized_return=(r["mean"] - random_stats.mean) / span if span > 0 else float("nan"),
                        flip_rate=r["flip_rate"], failure_rates=r.get("failures", {}), returns=tuple(r["returns"]),
                        top_action=meanings[r["top_action"]] if "top_action" in r else None,
                        top_action_share=r.get("top_action_share"), seed=plan.seed, budget=plan.budget.name))
    rows += worst_case_rows(plan, methods, cells, stats, random_stats.mean, span)
    attackers, named = {}, set()
    for c in cells:  # each director once, under its first cell's name
        if "attacker" in stats[c.artifact.path] and c.artifact.path not in named:
            named.add(c.artifact.path)
            attackers[f"learned adversary: {methods[c.method].decider.name}, target {c.target}, eps {c.eps:g}"] = \
                stats[c.artifact.path]["attacker"]
    return rows, random_stats.mean, attackers


def worst_case_rows(plan: StudyPlan, methods: list[MethodSpec], cells: list[EvalCell], stats: dict,
                    random_mean: float, span: float) -> list[Row]:
    """What a defender must assume: per method, eps and target evaluated under every attack of the
    study (two at least), a row of attack ``worst`` whose episode ``j`` returns the lowest return of
    episode ``j`` over the attacks (every cell plays the same seeded episodes) and succeeds only where
    it succeeds under every attack; its flip rate and failure rates are the attacks' highest."""
    attacks = plan.exp.attacks
    if len(attacks) < 2:
        return []
    found: dict[tuple[int, float, str | None], dict[str, dict]] = {}
    for cell in cells:
        if cell.attack != "none":
            found.setdefault((cell.method, cell.eps, cell.target), {})[cell.attack] = stats[cell.artifact.path]
    rows = []
    for (i, eps, target), by_attack in found.items():
        if set(by_attack) != set(attacks):
            continue
        returns = np.min([by_attack[a]["returns"] for a in attacks], axis=0)
        success = np.min([by_attack[a]["successes"] for a in attacks], axis=0)
        n, m = len(returns), methods[i]
        modes = {mode for a in attacks for mode in by_attack[a].get("failures", {})}
        rows.append(Row(method=m.method, level=m.level, draw=m.draw, attack=WORST, eps=eps, target=target, episodes=n,
                        mean_return=float(returns.mean()),
                        stderr=float(returns.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
                        success_rate=float(success.mean()) if plan.adapter.has_success else None,
                        normalized_return=(float(returns.mean()) - random_mean) / span if span > 0 else float("nan"),
                        flip_rate=max(by_attack[a]["flip_rate"] for a in attacks), returns=tuple(returns.tolist()),
                        failure_rates={mode: max(by_attack[a].get("failures", {}).get(mode, 0.0) for a in attacks)
                                       for mode in sorted(modes)},
                        seed=plan.seed, budget=plan.budget.name))
    return rows
