"""`kprc run`: from a checked program to trained policies, fitted fusion models and measured robustness.

Stages, each cached under the run directory by a hash of its inputs (so a rerun or a resumed run
recomputes only what changed or was not finished):

1. policies (`runtime.bind`): the main task, 4 more seeds of it for the ensemble, its adversarially
   trained copy (`runtime.learn.adversarial`, at the study's eps), every auxiliary task the knowledge
   levels use; trained in parallel processes;
2. fusion data: states of main-policy episodes in the benign environment, labelled with the main
   policy's argmax (eq. 7);
3. the state VAE, trained on reconstruction only and then frozen (DESIGN.md section 3);
4. one KPR fusion network per knowledge level (eq. 7), the no-state-node ablation on the last level,
   the MLP fusion baseline on the last level's auxiliary tasks, and the distilled student (Rusu et al.)
   of the main policy;
5. evaluation: every method benign and under every attack, eps and target, on the same seeded
   episodes, one cell per job in parallel processes (`EvalCell`);
6. results.json, results.csv, report.md, figures/*.png (`runtime.report`).

Run directory layout::

    RUN/policies/<task>[-seed<k>]-<hash>.pt   checkpoints (state dict + network spec)
    RUN/fusion/<model>-<hash>.pt              VAE, KPR and MLP fusion state dicts
    RUN/eval/<hash>.json                      one evaluated (method, condition) row
    RUN/results.json, results.csv, report.md, figures/
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import platform
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import gymnasium
import torch
from torch import nn
from torch.nn import functional as F
from tqdm import tqdm

from kprlang import ir, vocab
from kprlang.files import write_bytes_atomic, write_text_atomic
from runtime import envs
from runtime.attacks import make_attack
from runtime.bind import BindError, BoundPolicy, TrainJob, bind, derive_seed, stable_hash, train_job, train_missing
from runtime.budgets import BUDGETS, Budget
from runtime.evaluate import RandomDecider, run_episodes
from runtime.fusion.kpr import KPRNet, fusion_loss
from runtime.fusion.mlp import MLPFusion
from runtime.fusion.train import FusionConfig, fit_fusion
from runtime.fusion.vae import MLPVAE, fit_vae
from runtime.learn.distill import DistillConfig, distill
from runtime.methods import EnsembleMethod, KPRMethod, MLPFusionMethod, PolicyMethod, aux_distributions
from runtime.parallel import run_parallel, worker_context
from runtime.policies import build_network, freeze
from runtime.report import write_report
from runtime.results import Results, Row

class RunError(Exception):
    """A study that cannot run as asked; the message says why (and where in the .kpr file)."""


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


def describe_machine() -> dict[str, str]:
    """The host a study ran on: CPU model, the SIMD level torch's kernels use, core count, versions."""
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cpu_capability": torch.backends.cpu.get_cpu_capability(), "cores": str(os.cpu_count()),
            "platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__}


class _Stages:
    """Wall time per stage and progress bars that can be switched off."""

    def __init__(self, progress: bool):
        self.progress = progress
        self.timings: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        self.timings[name] = round(time.perf_counter() - t0, 2)

    def bar(self, total: int, desc: str) -> tqdm:
        return tqdm(total=total, desc=desc, disable=not self.progress, leave=False, dynamic_ncols=True)


def _check_env(program: ir.Program) -> None:
    at = f"{program.path}:{program.env.span.line}:{program.env.span.col}"
    if program.env.name != "goalgrid":
        raise RunError(f"{at}: env {program.env.name}: this runtime trains and evaluates the goalgrid "
                       "environment; its Atari and food-court adapters are not built yet")
    try:
        gymnasium.spec(program.env.gym_id)
    except gymnasium.error.Error as e:
        raise RunError(f"{at}: environment id {program.env.gym_id!r} is not registered with gymnasium ({e})") from None
    env = gymnasium.make(program.env.gym_id, **program.env.params)
    n = getattr(env.action_space, "n", None)
    env.close()
    if n != program.env.n_actions:
        raise RunError(f"{at}: {program.env.gym_id} has action space {env.action_space}; the {program.env.name} "
                       f"vocabulary declares {program.env.n_actions} actions {program.env.action_meanings}")


def _save_module(path: Path, module: nn.Module, meta: dict) -> None:
    buf = io.BytesIO()
    torch.save({"state_dict": {k: v.detach().cpu() for k, v in module.state_dict().items()}, "meta": meta}, buf)
    write_bytes_atomic(path, buf.getvalue())


def _load_module(path: Path, module: nn.Module) -> dict:
    payload = torch.load(path, weights_only=True, map_location="cpu")
    module.load_state_dict(payload["state_dict"])
    return payload["meta"]


def _goalgrid(program: ir.Program, n: int, seed: int, autoreset: bool = False) -> envs.GoalGridBatch:
    p = program.env.params
    return envs.GoalGridBatch(n, program.main.reward, size=p["size"], max_steps=p["max_steps"], seed=seed,
                              autoreset=autoreset)


def _fusion_data(program: ir.Program, main: nn.Module, episodes: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """States of ``episodes`` greedy main-policy episodes (benign) and the main policy's argmax on them."""
    env = _goalgrid(program, episodes, seed)
    obs = env.reset()
    states = []
    with torch.no_grad():
        while not env.done.all():
            x = torch.from_numpy(obs)
            states.append(x[torch.from_numpy(~env.done)])
            obs, *_ = env.step(main(x).argmax(dim=1).numpy())
    x = torch.cat(states)
    with torch.no_grad():
        return x, main(x).argmax(dim=1)


@dataclass
class FitJob:
    """One fusion model to fit on the shared fusion data (eq. 7 for KPR, cross-entropy for MLP fusion)."""

    name: str
    model: nn.Module
    aux_index: list[int]
    """Columns of the fusion data's aux distributions this model reads, in its own task order."""
    use_z: bool
    loss: str
    config: FusionConfig
    path: Path


LOSSES = {"eq7": fusion_loss, "ce": F.cross_entropy}


def _fit(job: FitJob) -> tuple[dict, dict]:
    """Worker: fit one fusion model on the context's ``aux_probs``, ``z`` and ``targets``; returns its
    state dict and training figures."""
    data = worker_context()
    device = data["targets"].device
    model = job.model.to(device)
    idx = torch.tensor(job.aux_index, device=device)
    result = fit_fusion(model, data["aux_probs"][:, idx], data["z"] if job.use_z else None,
                        data["targets"], job.config, LOSSES[job.loss])
    return {k: v.cpu() for k, v in model.state_dict().items()}, {"loss": result.loss, "accuracy": result.accuracy}


@dataclass(frozen=True)
class EvalCell:
    """One evaluated (method, condition): ``method`` indexes the evaluation context's deciders."""

    method: int
    attack: str
    eps: float
    target: str | None
    path: Path


def _evaluate(cell: EvalCell) -> dict:
    """Worker: run the evaluation episodes of one cell; the context holds the deciders, the main policy
    and the episode settings. The attack's generator is seeded by the (attack, eps) alone, so every
    method meets the same random draws where its inputs agree."""
    ctx = worker_context()
    decider = ctx["deciders"][cell.method]
    perturb = None
    if cell.attack != "none":
        victim = ctx["main"] if cell.target == "main" else decider.logits
        attacker = make_attack(cell.attack, cell.eps,
                               torch.Generator().manual_seed(derive_seed(ctx["seed"], cell.attack, cell.eps)))
        perturb = lambda x: attacker(victim, x)  # noqa: E731
    s = run_episodes(decider, _goalgrid(ctx["program"], ctx["n_eval"], ctx["eval_seed"]), perturb, ctx["device"])
    return {"mean": s.mean, "stderr": s.stderr, "success": float(s.success.mean()), "flip_rate": s.flip_rate}


def run_study(
    program: ir.Program,
    out: str | Path | None = None,
    budget: str | None = None,
    seed: int | None = None,
    device: str = "auto",
    episodes: int | None = None,
    progress: bool = True,
) -> Results:
    """Run the study ``program`` describes and write its report; returns the results.

    Results do not depend on the thread count: torch runs on one thread here (restored afterwards) and
    policies train in parallel processes.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run_study(program, out, budget, seed, device, episodes, progress)
    finally:
        torch.set_num_threads(threads)


def _run_study(program: ir.Program, out: str | Path | None, budget: str | None, seed: int | None, device: str,
               episodes: int | None, progress: bool) -> Results:
    exp = program.experiment
    b: Budget = BUDGETS[budget or exp.budget]
    seed = exp.seed if seed is None else seed
    run_dir = Path(out) if out is not None else Path("runs") / f"{program.path.stem}-{b.name}"
    device = resolve_device(device)
    _check_env(program)
    if episodes is not None and episodes < 1:
        raise RunError(f"--episodes must be at least 1, got {episodes}")
    n_eval = episodes or b.eval_episodes or exp.episodes or vocab.ENVIRONMENTS[program.env.name].paper_episodes
    stages = _Stages(progress)
    training: dict[str, dict] = {}

    levels = [program.rule_sets[name] for name in exp.levels]
    if not levels:
        raise RunError(f"{program.path}: no rule set to evaluate: declare `rules NAME {{ ... }}`")
    aux_names = [t for t in program.tasks if any(t in rs.tasks for rs in levels)]
    probe = _goalgrid(program, 8, derive_seed(seed, "probe")).reset()

    # 1. policies ------------------------------------------------------------------------------
    with stages.stage("policies"):
        jobs: dict[str, TrainJob] = {}
        main_task = program.main
        for task in [main_task, *(program.tasks[n] for n in aux_names)]:
            if isinstance(task.policy, ir.TrainSource):
                jobs[task.name] = train_job(program, task, b, seed, run_dir)
        # The ensemble's other seeds and the adversarially trained policy learn the main task's reward
        # (with the main task's learner options when it is trained, else the env's default learner).
        trained_main = main_task if isinstance(main_task.policy, ir.TrainSource) else main_task.model_copy(
            update={"policy": ir.TrainSource(learner=program.env.default_learner)})
        ensemble_names: list[str] = []
        if "ensemble" in exp.methods:
            for member in range(1, b.ensemble_size):
                job = train_job(program, trained_main, b, seed, run_dir, member)
                jobs[job.task] = job
                ensemble_names.append(job.task)
        adversarial_job = None
        if "adversarial" in exp.methods:
            adversarial_job = train_job(program, trained_main, b, seed, run_dir, adversarial=exp.eps)
            jobs[adversarial_job.task] = adversarial_job
        bar = stages.bar(sum(not j.path.exists() for j in jobs.values()), "training policies")
        try:
            train_missing(list(jobs.values()), b.train_workers, lambda task: (bar.update(), bar.set_postfix_str(task)))
        finally:
            bar.close()
        try:
            policies: dict[str, BoundPolicy] = {
                t.name: bind(program, t, jobs.get(t.name), probe) for t in [main_task, *(program.tasks[n] for n in aux_names)]
            }
            members = [bind(program, trained_main, jobs[n], probe) for n in ensemble_names]
            adversarial = bind(program, trained_main, adversarial_job, probe) if adversarial_job else None
        except BindError as e:
            raise RunError(str(e)) from None
        extra = [*zip(ensemble_names, members), *([(adversarial_job.task, adversarial)] if adversarial else [])]
        for name, bound in [*policies.items(), *extra]:
            if bound.source == "train":
                training[name] = {"train_return": bound.meta["train_return"], "seconds": round(bound.meta["seconds"], 1)}
    main_net = policies[main_task.name].net.to(device)
    aux_nets = {n: policies[n].net.to(device) for n in aux_names}

    # 2-4. fusion ------------------------------------------------------------------------------
    with stages.stage("fusion"):
        obs, targets = _fusion_data(program, policies[main_task.name].net, b.fusion_episodes, derive_seed(seed, "fusion-data"))
        obs, targets = obs.to(device), targets.to(device)
        fusion_dir = run_dir / "fusion"
        data_key = [policies[main_task.name].key, b.fusion_episodes, seed]

        vae = MLPVAE(obs.shape[1:], b.latent_dim, seed=derive_seed(seed, "vae")).to(device)
        vae_path = fusion_dir / f"vae-{stable_hash([data_key, dataclasses.asdict(b.vae), b.latent_dim])}.pt"
        if vae_path.exists():
            training["vae"] = _load_module(vae_path, vae)
        else:
            bar = stages.bar(b.vae.epochs, "fitting state VAE")
            loss = fit_vae(vae, obs, dataclasses.replace(b.vae, seed=derive_seed(seed, "vae-fit")),
                           progress=lambda e, l: (bar.update(), bar.set_postfix(loss=f"{l:.2f}")))
            bar.close()
            training["vae"] = {"loss": loss}
            _save_module(vae_path, vae, training["vae"])
        freeze(vae)
        with torch.no_grad():
            z = vae.embed(obs)
            all_probs = aux_distributions([aux_nets[n] for n in aux_names], obs)

        jobs_fit: list[FitJob] = []

        def fit_job(name: str, model: nn.Module, tasks: list[str], use_z: bool, loss: str, key: list) -> FitJob:
            job = FitJob(name=name, model=model, aux_index=[aux_names.index(t) for t in tasks], use_z=use_z,
                         loss=loss, config=dataclasses.replace(b.fusion, seed=derive_seed(seed, name, "fit")),
                         path=fusion_dir / f"{name}-{stable_hash(key)}.pt")
            jobs_fit.append(job)
            return job

        # (row method name, level, decider, what its decisions depend on)
        methods: list[tuple[str, str | None, object, str]] = [
            ("main", None, PolicyMethod("main", main_net), policies[main_task.name].key)]
        if "ensemble" in exp.methods:
            ensemble = EnsembleMethod("ensemble", [main_net, *(m.net.to(device) for m in members)])
            methods.append(("ensemble", None, ensemble, stable_hash([policies[main_task.name].key, *(m.key for m in members)])))
        if "adversarial" in exp.methods:
            methods.append(("adversarial", None, PolicyMethod("adversarial", adversarial.net.to(device)), adversarial.key))
        if "distillation" in exp.methods:
            teacher = policies[main_task.name]
            # A rule-based teacher is distilled into the network a trained main policy would have.
            spec = teacher.spec or b.dqn.network_spec(tuple(obs.shape[1:]), program.env.n_actions)
            config = DistillConfig(epochs=b.fusion.epochs, batch_size=b.fusion.batch_size, lr=b.fusion.lr,
                                   seed=derive_seed(seed, "distillation"))
            path = fusion_dir / f"distillation-{stable_hash([data_key, spec, dataclasses.asdict(config)])}.pt"
            if path.exists():
                student = build_network(spec).to(device)
                training["distillation"] = _load_module(path, student)
            else:
                student, training["distillation"] = distill(teacher.net, spec, obs, config)
                _save_module(path, student, training["distillation"])
            methods.append(("distillation", None, PolicyMethod("distillation", freeze(student)), path.stem))
        last = levels[-1]
        if "mlp_fusion" in exp.methods:
            job = fit_job("mlp_fusion", MLPFusion(len(last.tasks), program.env.n_actions, seed=derive_seed(seed, "mlp")),
                          list(last.tasks), False, "ce",
                          [data_key, [policies[t].key for t in last.tasks], dataclasses.asdict(b.fusion)])
            methods.append(("mlp_fusion", last.name,
                            MLPFusionMethod("mlp_fusion", [aux_nets[t] for t in last.tasks], job.model), job.path.stem))
        if "kpr" in exp.methods:
            for rs, use_state in [*((rs, True) for rs in levels), (last, False)]:
                name = f"kpr-{rs.name}" + ("" if use_state else "-no-state")
                tasks = list(rs.tasks)
                net = KPRNet(program.env.n_actions, [main_task.name, *tasks], [f.graph for f in rs.formulas],
                             b.latent_dim if use_state else None, use_state_node=use_state, seed=derive_seed(seed, name))
                job = fit_job(name, net, tasks, use_state, "eq7",
                              [data_key, [f.text for f in rs.formulas], [policies[t].key for t in tasks],
                               vae_path.name if use_state else None, dataclasses.asdict(b.fusion)])
                decider = KPRMethod(name, [aux_nets[t] for t in tasks], job.model, vae if use_state else None)
                methods.append(("kpr" if use_state else "kpr_no_state", rs.name, decider, job.path.stem))

        todo = [j for j in jobs_fit if not j.path.exists()]
        bar = stages.bar(len(todo), "fitting fusion models")

        def fitted(job: FitJob, result: tuple[dict, dict]) -> None:
            state_dict, info = result
            job.model.load_state_dict(state_dict)
            _save_module(job.path, job.model, info)
            bar.update()
            bar.set_postfix_str(job.name)

        try:
            run_parallel(_fit, todo, b.train_workers if device == "cpu" else 1, fitted,
                         {"aux_probs": all_probs, "z": z, "targets": targets})
        finally:
            bar.close()
        for job in jobs_fit:
            training[job.name] = _load_module(job.path, job.model)
            freeze(job.model.to(device))

    # 5. evaluation ------------------------------------------------------------------------------
    with stages.stage("evaluation"):
        eval_seed = derive_seed(seed, "eval")
        random_stats = run_episodes(RandomDecider(program.env.n_actions, derive_seed(seed, "random")),
                                    _goalgrid(program, n_eval, eval_seed), device=device)
        eps_values = sorted(set(exp.eps_sweep) | {exp.eps})
        conditions = [("none", 0.0, None)] + [(a, e, t) for a in exp.attacks for e in eps_values for t in exp.targets]
        cells: list[EvalCell] = []
        for i, (method_name, level, decider, method_key) in enumerate(methods):
            for attack, eps, target in conditions:
                # The main policy's own path is the main policy: its target = self cell is its target = main one.
                computed = "main" if method_name == "main" and target == "self" else target
                key = stable_hash([method_key, policies[main_task.name].key, attack, eps, computed, n_eval, eval_seed,
                                   program.env.params, str(program.main.reward)])
                cells.append(EvalCell(method=i, attack=attack, eps=eps, target=target,
                                      path=run_dir / "eval" / f"{key}.json"))
        todo: dict[Path, EvalCell] = {}  # each file once
        for cell in cells:
            if not cell.path.exists():
                todo.setdefault(cell.path, cell)
        bar = stages.bar(len(todo), "evaluating")

        def evaluated(cell: EvalCell, stats: dict) -> None:
            write_text_atomic(cell.path, json.dumps(stats))
            bar.update()
            bar.set_postfix_str(f"{methods[cell.method][2].name} {cell.attack} {cell.eps:g} {cell.target or ''}")

        context = {"deciders": [m[2] for m in methods], "main": main_net, "program": program, "n_eval": n_eval,
                   "eval_seed": eval_seed, "seed": seed, "device": device}
        try:
            run_parallel(_evaluate, list(todo.values()), b.train_workers if device == "cpu" else 1, evaluated,
                         context, [str(program.path.resolve().parent)])
        finally:
            bar.close()
        rows_raw: list[dict] = []
        for cell in cells:
            method_name, level = methods[cell.method][:2]
            rows_raw.append({"method": method_name, "level": level, "attack": cell.attack, "eps": cell.eps,
                             "target": cell.target, **json.loads(cell.path.read_text())})

    main_benign = next(r["mean"] for r in rows_raw if r["method"] == "main" and r["attack"] == "none")
    span = main_benign - random_stats.mean
    rows = tuple(
        Row(method=r["method"], level=r["level"], attack=r["attack"], eps=r["eps"], target=r["target"],
            episodes=n_eval, mean_return=r["mean"], stderr=r["stderr"], success_rate=r["success"],
            normalized_return=(r["mean"] - random_stats.mean) / span if span > 0 else float("nan"),
            flip_rate=r["flip_rate"], seed=seed, budget=b.name)
        for r in rows_raw
    )
    results = Results(program=str(program.path), env=program.env.name, budget=b.name, seed=seed, device=device,
                      episodes=n_eval, random_return=random_stats.mean, rows=rows, timings=stages.timings,
                      training=training, machine=describe_machine())
    with stages.stage("report"):
        write_report(results, program, run_dir)
    return results
