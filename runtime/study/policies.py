"""Stage 1: every policy the study reads, trained where the file says ``train(...)`` (in parallel
processes, each a pure function of its job) and bound (`runtime.policy.bind`) to a network.

What is trained: the main task; ``ensemble_size - 1`` more seeds of it for the methods that read the
ensemble (the ensemble, ``kpr_members``); its adversarially trained copy (`runtime.learn.adversarial`, at
the study's eps); every auxiliary task the knowledge levels use. The ensemble's seeds and the adversarial
copy learn the main task's reward with the main task's learner options when it is trained (else the
env's default learner), but never its ``seed`` option: each member draws its own seed, so the ensemble
is never 5 copies of one policy.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

from kprlang import ir, registry
from runtime.policy.bind import BoundPolicy, bind, load_trained
from runtime.envs import EnvAdapter
from runtime.learn.adversarial import AdversarialConfig, UnionAdversary
from runtime.learn.bc import BCConfig, DemonstrationLoss, pretrain
from runtime.learn.dqn import DQNConfig, train_dqn
from runtime.learn.ppo import PPOConfig, train_ppo
from runtime.exec.logs import MetricRows, Progress, log
from runtime.policy.checkpoint import checkpoint_bytes, read_checkpoint
from runtime.results import describe_origin
from runtime.exec.store import Artifact
from runtime.study.plan import StudyPlan


@dataclass(frozen=True)
class TrainJob:
    """One policy to train: everything its learner (DQN or PPO, by the config's type) needs, and where
    its checkpoint, curve and resume file go."""

    task: str
    """The policy's name (the task, ``-seed<k>`` for an ensemble member, ``-adversarial``)."""
    reward: ir.Reward
    config: DQNConfig | PPOConfig
    adapter: EnvAdapter
    artifact: Artifact
    adversarial: AdversarialConfig | None = None
    device: str = "cpu"
    """Where the learner runs (the study's ``--device``; the checkpoint is written from the CPU)."""
    bc: BCConfig | None = None
    """``train(dqn, init = bc)``: clone the env's expert first (`runtime.learn.bc`), then refine."""
    until: int | None = None
    """PPO: stop after this many agent steps of the config's run (the budget's ``ppo_until``)."""

    @property
    def curve_path(self):
        return self.artifact.path.parent.parent / "logs" / f"{self.artifact.path.stem}.csv"

    @property
    def resume_path(self):
        """Where the learner keeps its resume file until the policy is written."""
        return self.artifact.path.with_suffix(".resume")


@dataclass(frozen=True)
class Policies:
    """The stage's output."""

    main: BoundPolicy
    aux: dict[str, BoundPolicy]
    members: tuple[BoundPolicy, ...]
    """The ensemble's other seeds (the main policy is its first member)."""
    adversarial: BoundPolicy | None
    trained: dict[str, BoundPolicy]
    """Every policy trained by this study, by job name (for the training summary and curves)."""
    main_note: str | None = None
    """Which seed the main policy is and why, where the budget selects it (``select_main``)."""


def learner_config(plan: StudyPlan, learner: str, options: dict, seed: int, with_seed_option: bool = True
                   ) -> DQNConfig | PPOConfig:
    """The budget's preset of ``learner`` with a task's `train(learner, ...)` options applied (``steps``
    are DQN's env steps; ``frames`` are PPO's emulator frames, ``frames // frame_skip`` agent steps);
    ``seed`` unless the options name one (and ``with_seed_option``). ``init`` and ``demos`` are the
    cloning's (`bc_config`)."""
    overrides = {k: v for k, v in options.items() if (with_seed_option or k != "seed") and k not in ("init", "demos")}
    if "steps" in overrides:
        overrides["total_steps"] = overrides.pop("steps")
    if "frames" in overrides:
        overrides["total_steps"] = int(overrides.pop("frames")) // int(plan.adapter.params.get("frame_skip", 1))
    overrides.setdefault("seed", seed)
    base = plan.budget.preset(learner)
    if learner == "ppo" and len(plan.adapter.observation_space.shape) != 3:
        base = dataclasses.replace(base, arch="mlp")
    return dataclasses.replace(base, **overrides)


def bc_config(plan: StudyPlan, options: dict) -> BCConfig | None:
    """The budget's cloning preset where the options say ``init = bc`` (``demos`` episodes), else None."""
    if options.get("init") != "bc":
        return None
    return dataclasses.replace(plan.budget.bc, episodes=int(options.get("demos", plan.budget.bc.episodes)))


def train_job(plan: StudyPlan, task: ir.Task, member: int = 0, adversarial: float | None = None) -> TrainJob:
    """The training job of a `train(...)` task; ``member`` > 0: another seed of it (the ensemble);
    ``adversarial``: its adversarially trained copy at that eps."""
    assert isinstance(task.policy, ir.TrainSource)
    name = task.name if member == 0 else f"{task.name}-seed{member}"
    adv = None
    if adversarial is not None:
        name = f"{name}-adversarial"
        adv = AdversarialConfig(eps=adversarial, seed=plan.seed_of("adversary", name),
                                settings=plan.budget.attacks)
    copy = member > 0 or adversarial is not None  # a copy never takes the file's `seed = N`
    config = learner_config(plan, task.policy.learner, task.policy.options, plan.seed_of("policy", task.name, member),
                            with_seed_option=not copy)
    bc = bc_config(plan, task.policy.options)
    until = plan.budget.ppo_until if task.policy.learner == "ppo" and "frames" not in task.policy.options else None
    key = {"env": plan.adapter.cache_key(), "reward": str(task.reward), "learner": task.policy.learner,
           "config": config, "adversarial": adv}
    if bc is not None:
        key["bc"] = bc
    if until is not None:  # absent otherwise: the keys of whole runs are as they were
        key["until"] = until
    artifact = plan.store.artifact("policies", name, key)
    return TrainJob(task=name, reward=task.reward, config=config, adapter=plan.adapter, artifact=artifact,
                    adversarial=adv, device=plan.device, bc=bc, until=until)


def _train(job: TrainJob) -> None:
    """Worker: train one policy; write its training curve, then publish its checkpoint. The learner
    resumes from its resume file where a killed run left one (a behaviour-cloned DQN clones again, then
    goes on from the file's weights); the file is deleted once the policy is written."""
    adversary = UnionAdversary(job.adversarial, job.device) if job.adversarial is not None else None
    curve = MetricRows()
    make_env = lambda n, rng: job.adapter.make(job.reward, n, rng)  # noqa: E731
    job.resume_path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(job.config, PPOConfig):
        net, info = train_ppo(make_env, job.config, job.device, log=curve, adversary=adversary,
                              checkpoint=job.resume_path, until=job.until)
    else:
        init, cloned, demo_loss = None, None, None
        if job.bc is not None:  # cloned from the expert (DAgger rounds included), refined with J_BC kept
            spec = job.config.network_spec(job.adapter.observation_space.shape, job.adapter.n_actions)
            init, demos, cloned = pretrain(spec, make_env, job.bc, job.config.seed, job.device)
            demo_loss = DemonstrationLoss(demos, job.bc, job.config.seed, job.device)
        net, info = train_dqn(make_env, job.config, job.device, log=curve, adversary=adversary, init=init,
                              extra_loss=demo_loss, checkpoint=job.resume_path)
        if cloned is not None:
            info["seconds"] += cloned["seconds"]
    meta = {"task": job.task, "reward": str(job.reward), "config": dataclasses.asdict(job.config),
            "train_return": info["train_return"], "seconds": info["seconds"], "updates": info["updates"]}
    if job.bc is not None:
        meta["bc"] = {"config": dataclasses.asdict(job.bc), **cloned}
    if adversary is not None:
        meta["adversarial"] = {"eps": job.adversarial.eps, "attacks": list(job.adversarial.attacks),
                               "clean_weight": job.adversarial.clean_weight, "minibatches": adversary.counts}
    curve.write(job.curve_path)
    job.artifact.publish(checkpoint_bytes(net, info["spec"], meta))
    job.resume_path.unlink(missing_ok=True)


def _train_missing(plan: StudyPlan, jobs: list[TrainJob]) -> None:
    """Train the jobs whose checkpoints are missing or damaged, in parallel processes."""
    todo = [j for j in jobs if plan.store.load(j.artifact, read_checkpoint) is None]
    todo.sort(key=lambda j: j.adversarial is None)  # the longest (~5x a plain policy) first: no idle worker at the end
    with Progress(len(todo), "training policies") as progress:
        plan.executor.run(_train, todo, plan.budget.train_workers, lambda job, _: progress.update(job.task),
                          import_paths=plan.import_paths)


def _load(program: ir.Program, task: ir.Task, job: TrainJob, probe) -> BoundPolicy:
    """The policy ``job`` trained for ``task`` (`runtime.policy.bind.load_trained`), with its curve."""
    return load_trained(program, task, job.artifact.path, job.curve_path, probe)


def _train_return(policy: BoundPolicy) -> float:
    value = float((policy.meta or {}).get("train_return", float("nan")))
    return value if math.isfinite(value) else -math.inf


def train_policies(plan: StudyPlan, ensure: Callable[[StudyPlan, list[TrainJob]], None] = _train_missing) -> Policies:
    """Train what is missing and bind every policy. With the budget's ``select_main`` (and a trained main
    task and the ensemble), the main policy is the ensemble seed of best final training return, and the
    adversarial copy trains after the ensemble, with that seed.

    ``ensure(plan, jobs)`` makes the jobs' checkpoints exist before they are bound: the study trains
    what is missing (`_train_missing`); `runtime.api.load_policy` passes one that never trains and
    raises where a checkpoint is missing or unreadable."""
    exp, program = plan.exp, plan.program
    main_task = program.main
    tasks = [main_task, *(program.tasks[n] for n in plan.aux_names)]
    jobs: dict[str, TrainJob] = {t.name: train_job(plan, t) for t in tasks if isinstance(t.policy, ir.TrainSource)}
    trained_main = main_task if isinstance(main_task.policy, ir.TrainSource) else main_task.model_copy(
        update={"policy": ir.TrainSource(learner=program.env.default_learner)})
    member_jobs = [train_job(plan, trained_main, member) for member in range(1, plan.budget.ensemble_size)] \
        if any("ensemble" in m.reads for m in registry.METHODS.values() if m.selected_by in exp.methods) else []
    select = plan.budget.select_main and main_task.name in jobs and bool(member_jobs)
    wants_adversarial = "adversarial" in exp.methods
    adversarial_job = train_job(plan, trained_main, adversarial=exp.eps) if wants_adversarial and not select else None
    probe = plan.probe()
    # checkpoints and rules first: a bad one is reported (a BindError) before any training
    given = {t.name: bind(program, t, probe, call_timeout=plan.call_timeout) for t in tasks if t.name not in jobs}
    for name, policy in given.items():
        log.info("recycled policy %s: %s", name, describe_origin(policy.origin))

    aux_jobs = [j for name, j in jobs.items() if name != main_task.name]
    if select:  # the seeds first, then the auxiliary policies beside the adversarial copy of the chosen seed
        ensure(plan, [jobs[main_task.name], *member_jobs])
    else:
        ensure(plan, [*jobs.values(), *member_jobs, *([adversarial_job] if adversarial_job else [])])
    bound = dict(given)
    if main_task.name in jobs:
        bound[main_task.name] = _load(program, main_task, jobs[main_task.name], probe)
    seeds = [bound[main_task.name], *(_load(program, trained_main, j, probe) for j in member_jobs)]
    chosen, note = 0, None
    if select:
        chosen, note = _select_main(plan, [jobs[main_task.name], *member_jobs], seeds)
        if wants_adversarial:
            adversarial_job = train_job(plan, trained_main, chosen, adversarial=exp.eps)
        ensure(plan, [*aux_jobs, *([adversarial_job] if adversarial_job else [])])
    bound.update({j.task: _load(program, program.tasks[j.task], j, probe) for j in aux_jobs})
    adversarial = _load(program, trained_main, adversarial_job, probe) if adversarial_job else None
    by_job = {**{j.task: bound[j.task] for j in jobs.values()}, **{j.task: m for j, m in zip(member_jobs, seeds[1:])},
              **({adversarial_job.task: adversarial} if adversarial_job else {})}
    return Policies(main=seeds[chosen], aux={n: bound[n] for n in plan.aux_names},
                    members=tuple(p for i, p in enumerate(seeds) if i != chosen),
                    adversarial=adversarial, trained=by_job, main_note=note)


def _select_main(plan: StudyPlan, jobs: list[TrainJob], seeds: list[BoundPolicy]) -> tuple[int, str]:
    """The index of the main task's seed of best final training return (the first of equals), and the
    report's sentence saying so."""
    returns = [_train_return(p) for p in seeds]
    chosen = max(range(len(seeds)), key=lambda i: (returns[i], -i))
    listed = ", ".join(f"{j.task} {p.meta['train_return']:.4g}" for j, p in zip(jobs, seeds))
    return chosen, (f"{jobs[chosen].task}, the best final training return (mean of the last 100 training episodes) of "
                    f"the main task's {len(seeds)} seeds: {listed}; budget `{plan.budget.name}` selects the main policy "
                    "so, and the adversarial copy trains with its seed")
