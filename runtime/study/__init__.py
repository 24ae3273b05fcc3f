"""`kprc run`: the study a checked program describes, as its list of stages.

    plan -> (per seed) policies -> fusion data -> state encoder -> fusion models -> formula figures
         -> evaluation -> report

Each stage is a module of this package with typed inputs and outputs; every artifact a stage makes is
stored under the run directory by `runtime.exec.store` with a key that covers all its inputs, so a rerun or
a resumed run recomputes only what changed or was not finished. The run directory::

    RUN/run.log                               stages, timings, artifacts built or reused, warnings
    RUN/run.lock                              held by the run in progress (`runtime.exec.store.ArtifactStore.lock`)
    RUN/policies/<policy>-<key>.pt            trained policies (state dict + network spec + meta)
    RUN/logs/<policy>-<key>.csv               their training curves (CleanRL's metric names)
    RUN/fusion/<model>-<key>.pt               VAE, KPR, MLP fusion and distilled networks
    RUN/fusion/formulas-<key>.json            what each formula of a KPR network does (`runtime.study.formulas`)
    RUN/eval/cell-<key>.json                  one evaluated (method, condition)
    RUN/<kind>/<file>.sha256                  each artifact's SHA-256, checked on every load
    RUN/results.json, results.csv, report.md, figures/

results.json also records what the run was made from (`runtime.results.RunSource`: the .kpr file's
absolute path and digest, the budget's hash), so `runtime.api.load_policy` can rebuild its methods.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from gymnasium import spaces

from kprlang import ir
from runtime.study.budgets import Budget
from runtime.exec.logs import Stages, console_progress, log, open_run_log, stopped_by
from runtime.exec.local import LOCAL
from runtime.exec.executor import Executor
from runtime.report.figures import draw_figures
from runtime.report.write import write_report
from runtime.results import Results
from runtime.report.stats import summarise
from runtime.study.data import EncoderJob, collect, fit_state_encoder, fusion_data_key, state_encoder_model
from runtime.study.evaluation import evaluate
from runtime.study.formulas import diagnose_formulas
from runtime.study.models import MethodAssembly, assemble_methods, build_methods
from runtime.errors import RunError
from runtime.study.plan import StudyPlan, describe_machine, installed_versions, make_plan, run_source
from runtime.study.policies import TrainJob, train_policies
from runtime.exec.usercode import DEFAULT_CALL_TIMEOUT
from runtime.learn.attacker import director_record


def _training_figures(meta: dict) -> dict:
    """A trained policy's row of the report's training table: its final training return and seconds,
    and for a cloned policy (`train(dqn, init = bc)`) the clone's fit to the labelled states and the
    fraction of the last DAgger round's episodes it completed."""
    figures = {"train_return": meta["train_return"], "seconds": round(meta["seconds"], 1)}
    if "bc" in meta:
        figures["clone_accuracy"] = meta["bc"]["accuracy"]
        if meta["bc"]["clone_success"]:
            figures["clone_success"] = meta["bc"]["clone_success"][-1]
    return figures


def _say(sentence: str) -> None:
    """A line on the console, whatever the progress setting (a run waiting for another's run directory)."""
    print(f"kprc run: {sentence}", file=sys.stderr, flush=True)


def run_study(program: ir.Program, out: str | Path | None = None, budget: str | Budget | None = None,
              seed: int | None = None, device: str = "auto", episodes: int | None = None,
              progress: bool = True, seeds: tuple[int, ...] | None = None, executor: Executor = LOCAL,
              call_timeout: float | None = DEFAULT_CALL_TIMEOUT) -> Results:
    """Run the study ``program`` describes and write its report; returns the results.

    Each study seed is a whole replicate (policies, fusion data and models, evaluation), its artifacts
    keyed by the seed, so a run whose seeds overlap another's reuses them. Results do not depend on the
    thread count: torch runs on one thread here (restored afterwards) and the jobs run in parallel
    processes of one thread each, on this machine or as Ray tasks (``executor``, `runtime.exec.executor.Executor`).
    ``call_timeout``: the seconds each call of a `rule(...)` or `module(...)` policy may take (None or 0: no
    limit); one that runs past it ends the run with a `RunError` (`runtime.exec.usercode`).
    A run holds its run directory (`runtime.exec.store.ArtifactStore.lock`): another run on it waits, then reuses
    what this one made.
    """
    plan = make_plan(program, out=out, budget=budget, seed=seed, device=device, episodes=episodes, seeds=seeds,
                     executor=executor, call_timeout=call_timeout)
    source = run_source(plan)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    stages = Stages()
    start = time.time()
    try:
        with open_run_log(plan.run_dir), console_progress(progress), plan.store.lock(_say) as waited:
            log.info("kprc run %s: budget %s, seeds %s, device %s, %d evaluation episodes per cell",
                     program.path, plan.budget.name, ", ".join(map(str, plan.seeds)), plan.device, plan.n_eval)
            if waited is not None:
                log.info(waited)
            for note in plan.notes():
                log.warning(note)
            rows, random_returns, training, curves, mains, formulas = [], [], {}, {}, [], []
            recycled: dict[str, dict[str, str]] = {}
            for s in plan.seeds:
                replicate = plan.at(s)
                tag = "" if len(plan.seeds) == 1 else f" (seed {s})"
                with stages.stage("policies" + tag):
                    policies = train_policies(replicate)
                recycled.update({p.task: p.origin for p in (policies.main, *policies.aux.values()) if p.origin})
                if policies.main_note:
                    mains.append(policies.main_note + tag)
                    log.info("main policy: %s", policies.main_note)
                with stages.stage("fusion" + tag):
                    data = collect(replicate, policies)
                    encoder = fit_state_encoder(replicate, data)
                    methods, fitted = build_methods(replicate, policies, data, encoder)
                with stages.stage("formulas" + tag):
                    formulas += diagnose_formulas(replicate, policies, data, methods, fitted)
                with stages.stage("evaluation" + tag):
                    seed_rows, random_return, attackers = evaluate(replicate, methods)
                rows += seed_rows
                random_returns.append(random_return)
                trained = {name: _training_figures(p.meta) for name, p in policies.trained.items()}
                training.update({name + tag: info for name, info in {**trained, **fitted, **attackers}.items()})
                suffix = "" if len(plan.seeds) == 1 else f"-seed{s}"
                curves.update({name + suffix: p.curve for name, p in policies.trained.items() if p.curve is not None})
            exp = plan.exp
            summary, aggregates = summarise(rows, exp.eps, exp.attacks, exp.targets)
            results = Results(program=str(Path(program.path).resolve()), env=program.env.name, budget=plan.budget.name,
                              seed=plan.seeds[0], seeds=plan.seeds, device=plan.device, episodes=plan.n_eval,
                              fusion_data=exp.fusion_data,
                              ensemble_size=plan.budget.ensemble_size,
                              random_return=sum(random_returns) / len(random_returns), rows=tuple(rows),
                              summary=summary, aggregates=aggregates, timings=stages.timings, training=training,
                              main_policy=tuple(mains), source=source, formulas=tuple(formulas),
                              machine=describe_machine(), packages=installed_versions(), recycled=recycled,
                              attack_protocol=plan.eval_attacks.record(exp.protocol, exp.attacks,
                                                                          director_record(plan.budget.attacker)),
                              built=plan.store.made_since(start))
            with stages.stage("report"):
                figures = draw_figures(results, program, curves)
            results = results.model_copy(update={"timings": dict(stages.timings)})  # the report's own, too
            write_report(results, program, plan.run_dir, figures)
            return results
    except OSError as e:  # the run directory cannot be made or written: a file in the way, a full disk
        raise RunError(stopped_by(e, plan.run_dir)) from None
    finally:
        torch.set_num_threads(threads)


@dataclass(frozen=True)
class StoredMethods:
    """A replicate's methods as its stages build them, before any fitted weights are loaded: the main
    task's observation space, the state VAE's job and the methods' assembly (`MethodAssembly`)."""

    observation_space: spaces.Box
    encoder: EncoderJob
    assembly: MethodAssembly


def stored_methods(plan: StudyPlan, *, ensure: Callable[[StudyPlan, list[TrainJob]], None], device: str
                   ) -> StoredMethods:
    """The stages of `run_study` up to the fusion models, in its order, computing nothing a run
    stores: the policies bound with ``ensure(plan, jobs)`` in place of training (it raises where a
    checkpoint is missing), the fusion data's key in place of the data, the VAE and fusion networks
    freshly initialised beside their artifacts. `runtime.api.load_policy` loads a finished run's
    methods from it."""
    policies = train_policies(plan, ensure=ensure)
    env = plan.adapter.make(plan.program.main.reward, 1, 0, autoreset=False)
    space = env.single_observation_space
    env.close()
    data_key = fusion_data_key(plan, policies)
    encoder = state_encoder_model(plan, data_key, space.shape, device)
    assembly = assemble_methods(plan, policies, data_key, space.shape, encoder.vae, encoder.artifact.path.name, device)
    return StoredMethods(space, encoder, assembly)


__all__ = ["Executor", "RunError", "StoredMethods", "run_study", "stored_methods"]
