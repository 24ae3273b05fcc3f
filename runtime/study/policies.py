"""Stage 1: every policy the study reads, trained where the file says ``train(...)`` (in parallel
processes, each a pure function of its job) and bound (`runtime.bind`) to a network.

What is trained: the main task; ``ensemble_size - 1`` more seeds of it for the ensemble; its
adversarially trained copy (`runtime.learn.adversarial`, at the study's eps); every auxiliary task the
knowledge levels use. The ensemble's seeds and the adversarial copy learn the main task's reward with
the main task's learner options when it is trained (else the env's default learner), but never its
``seed`` option: each member draws its own seed, so the ensemble is never 5 copies of one policy.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from kprlang import ir
from runtime.bind import BindError, BoundPolicy, bind
from runtime.envs import EnvAdapter
from runtime.learn.adversarial import AdversarialConfig, UnionAdversary
from runtime.learn.dqn import DQNConfig, train_dqn
from runtime.learn.ppo import PPOConfig, train_ppo
from runtime.logs import MetricRows, Progress
from runtime.parallel import run_parallel
from runtime.policies import read_checkpoint, save_checkpoint
from runtime.store import Artifact
from runtime.study.plan import RunError, StudyPlan


@dataclass(frozen=True)
class TrainJob:
    """One policy to train: everything its learner (DQN or PPO, by the config's type) needs, and where
    its checkpoint, curve and (PPO) resume file go."""

    task: str
    """The policy's name (the task, ``-seed<k>`` for an ensemble member, ``-adversarial``)."""
    reward: ir.Reward
    config: DQNConfig | PPOConfig
    adapter: EnvAdapter
    artifact: Artifact
    adversarial: AdversarialConfig | None = None
    device: str = "cpu"
    """Where the learner runs (the study's ``--device``; the checkpoint is written from the CPU)."""

    @property
    def curve_path(self):
        return self.artifact.path.parent.parent / "logs" / f"{self.artifact.path.stem}.csv"

    @property
    def resume_path(self):
        """Where a learner that checkpoints (PPO) keeps its resume file until the policy is written."""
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


def learner_config(plan: StudyPlan, learner: str, options: dict, seed: int, with_seed_option: bool = True
                   ) -> DQNConfig | PPOConfig:
    """The budget's preset of ``learner`` with a task's `train(learner, ...)` options applied (``steps``
    are DQN's env steps; ``frames`` are PPO's emulator frames, ``frames // frame_skip`` agent steps);
    ``seed`` unless the options name one (and ``with_seed_option``)."""
    overrides = {k: v for k, v in options.items() if with_seed_option or k != "seed"}
    if "steps" in overrides:
        overrides["total_steps"] = overrides.pop("steps")
    if "frames" in overrides:
        overrides["total_steps"] = int(overrides.pop("frames")) // int(plan.adapter.params.get("frame_skip", 1))
    overrides.setdefault("seed", seed)
    base = plan.budget.preset(learner)
    if learner == "ppo" and len(plan.adapter.observation_space.shape) != 3:
        base = dataclasses.replace(base, arch="mlp")
    return dataclasses.replace(base, **overrides)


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
    artifact = plan.store.artifact("policies", name, {
        "env": plan.adapter.cache_key(), "reward": str(task.reward), "learner": task.policy.learner,
        "config": config, "adversarial": adv})
    return TrainJob(task=name, reward=task.reward, config=config, adapter=plan.adapter, artifact=artifact,
                    adversarial=adv, device=plan.device)


def _train(job: TrainJob) -> None:
    """Worker: train one policy; write its training curve, then its checkpoint (atomically). PPO resumes
    from its resume file where a killed run left one, and deletes it once the policy is written."""
    adversary = UnionAdversary(job.adversarial, job.device) if job.adversarial is not None else None
    curve = MetricRows()
    make_env = lambda n, rng: job.adapter.make(job.reward, n, rng)  # noqa: E731
    if isinstance(job.config, PPOConfig):
        job.resume_path.parent.mkdir(parents=True, exist_ok=True)
        net, info = train_ppo(make_env, job.config, job.device, log=curve, adversary=adversary,
                              checkpoint=job.resume_path)
    else:
        net, info = train_dqn(make_env, job.config, job.device, log=curve, adversary=adversary)
    meta = {"task": job.task, "reward": str(job.reward), "config": dataclasses.asdict(job.config),
            "train_return": info["train_return"], "seconds": info["seconds"], "updates": info["updates"]}
    if adversary is not None:
        meta["adversarial"] = {"eps": job.adversarial.eps, "attacks": list(job.adversarial.attacks),
                               "clean_weight": job.adversarial.clean_weight, "minibatches": adversary.counts}
    curve.write(job.curve_path)
    save_checkpoint(job.artifact.path, net, info["spec"], meta)
    job.resume_path.unlink(missing_ok=True)


def train_policies(plan: StudyPlan) -> Policies:
    exp, program = plan.exp, plan.program
    main_task = program.main
    tasks = [main_task, *(program.tasks[n] for n in plan.aux_names)]
    jobs: dict[str, TrainJob] = {t.name: train_job(plan, t) for t in tasks if isinstance(t.policy, ir.TrainSource)}
    trained_main = main_task if isinstance(main_task.policy, ir.TrainSource) else main_task.model_copy(
        update={"policy": ir.TrainSource(learner=program.env.default_learner)})
    member_jobs = [train_job(plan, trained_main, member) for member in range(1, plan.budget.ensemble_size)] \
        if "ensemble" in exp.methods else []
    adversarial_job = train_job(plan, trained_main, adversarial=exp.eps) if "adversarial" in exp.methods else None
    every = [*jobs.values(), *member_jobs, *([adversarial_job] if adversarial_job else [])]
    probe = plan.probe()
    try:  # checkpoints and rules first: a bad one is reported before any training
        given = {t.name: bind(program, t, None, probe) for t in tasks if t.name not in jobs}
    except BindError as e:
        raise RunError(str(e)) from None

    todo = [j for j in every if plan.store.load(j.artifact, read_checkpoint) is None]  # missing or damaged
    todo.sort(key=lambda j: j.adversarial is None)  # the longest (~10x a plain policy) first: no idle worker at the end
    with Progress(len(todo), "training policies", plan.progress) as progress:
        run_parallel(_train, todo, plan.budget.train_workers, lambda job, _: progress.update(job.task),
                     import_paths=plan.import_paths)

    try:
        bound = {**given, **{t.name: bind(program, t, jobs[t.name], probe) for t in tasks if t.name in jobs}}
        members = tuple(bind(program, trained_main, j, probe) for j in member_jobs)
        adversarial = bind(program, trained_main, adversarial_job, probe) if adversarial_job else None
    except BindError as e:
        raise RunError(str(e)) from None
    by_job = {**{j.task: bound[j.task] for j in jobs.values()}, **{j.task: m for j, m in zip(member_jobs, members)},
              **({adversarial_job.task: adversarial} if adversarial_job else {})}
    return Policies(main=bound[main_task.name], aux={n: bound[n] for n in plan.aux_names}, members=members,
                    adversarial=adversarial, trained=by_job)
