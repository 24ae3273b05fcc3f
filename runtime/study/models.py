"""Stage 4: the compared methods (paper section 4), each a `MethodSpec`, with the fusion models they
need fitted on the fusion data: one KPR network per knowledge level (eq. 7), the no-state-node
ablation on the last level, the MLP fusion baseline on the last level's auxiliary tasks, the
distilled student (Rusu et al. 2016) of the main policy, and beyond the paper ``kpr_at``: per level, KPR's
network fitted on the fusion data plus their states attacked against the main policy
(`runtime.study.data.attacked_states`), labelled with the clean action; ``kpr_members``: per level, KPR's
network without the state node whose main task node carries the ensemble's mean distribution
(`MEMBERS_DROPOUT`). Fusion fits run in parallel processes.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from kprlang import ir, registry
from runtime.fusion.kpr import KPRNet, fusion_loss
from runtime.fusion.mlp import MLPFusion
from runtime.fusion.train import FusionConfig, fit_fusion
from runtime.fusion.vote import vote
from runtime.learn.distill import TEMPERATURE, DistillConfig, distill
from runtime.exec.logs import Progress
from runtime.fusion.methods import EnsembleMethod, KPRMethod, MeanPolicy, MLPFusionMethod, PolicyMethod, aux_distributions
from runtime.exec.executor import worker_context
from runtime.policy.checkpoint import build_network, checkpoint_bytes, freeze, load_into
from runtime.policy.decider import Decider
from runtime.exec.store import Artifact, stable_hash
from runtime.study.data import SPLIT, FusionData, StateEncoder, attack_spec, attacked_states
from runtime.study.plan import StudyPlan
from runtime.study.policies import Policies


MEMBERS_DROPOUT = 0.5
"""``kpr_members``: the fraction of training states whose main leaf (the ensemble's mean distribution) is
replaced by KPR's learned embedding, so that the network learns to decide from the auxiliary leaves too."""


@dataclass(frozen=True)
class MethodSpec:
    """One row group of the results: a method (a `kprlang.registry.METHODS` key) at a level."""

    method: str
    level: str | None
    decider: Decider
    key: str
    """What its decisions are a function of (part of its evaluation cells' keys)."""
    draw: int | None = None
    """The draw of a sampled level (`ir.RuleSet.drawn`)."""

    @property
    def info(self) -> registry.Method:
        return registry.METHODS[self.method]


@dataclass(frozen=True)
class FitJob:
    """One fusion model to fit on the shared fusion data."""

    name: str
    model: nn.Module
    spec: dict[str, Any]
    """The model's constructor settings (saved as its checkpoint's spec, part of its key)."""
    aux_index: list[int]
    """Columns of the fit's leaf table (`FitContext.aux_probs`) this model reads, in its own input order."""
    use_z: bool
    loss: Callable[[Tensor, Tensor], Tensor]
    """``loss(logits, targets)``: `fusion_loss` (eq. 7) for KPR, cross-entropy for MLP fusion."""
    config: FusionConfig
    artifact: Artifact
    attacked: bool = False
    """Also train on the attacked copies of the states (``kpr_at``), labelled with the clean targets."""


@dataclass(frozen=True)
class FitContext:
    """What every fit of a batch reads (sent once per worker process)."""

    aux_probs: Tensor
    """``(N, n_aux (+ 1), |A|)``: the fusion data's aux distributions (`StudyPlan.aux_names` order), then,
    where a ``kpr_members`` fit needs it, the ensemble's mean distribution (column ``n_aux``)."""
    z: Tensor | None
    targets: Tensor
    held_out: Tensor
    """``(N,)`` bool: the held-out episodes' states (`FusionData.held_out`), never fitted on."""
    attacked: tuple[Tensor, Tensor] | None = None
    """The attacked states' aux distributions and latents (`attacked_states`), where a job needs them."""


def agreement(model: nn.Module, aux_probs: Tensor, z: Tensor | None, targets: Tensor) -> dict[str, Any]:
    """A fitted fusion model's agreement with the main policy's action ``targets`` ``(B,)``: the fraction
    of the states where its decision is the main policy's; for a KPR network (logits ``(B, F, A)``) its
    vote's (eq. 8), with each formula policy's own (its argmax) as ``formulas``. NaN on no state."""
    if len(targets) == 0:
        return {"agreement": float("nan"), **({"formulas": []} if isinstance(model, KPRNet) else {})}
    with torch.no_grad():
        logits = torch.cat([model(aux_probs[i:i + 4096], None if z is None else z[i:i + 4096])
                            for i in range(0, len(targets), 4096)])
    if logits.dim() == 2:
        return {"agreement": float((logits.argmax(dim=1) == targets).float().mean())}
    decided = vote(F.softmax(logits, dim=-1))[1]
    per_formula = (logits.argmax(dim=-1) == targets.unsqueeze(1)).float().mean(dim=0)
    return {"agreement": float((decided == targets).float().mean()), "formulas": per_formula.tolist()}


def _fit(job: FitJob) -> tuple[dict, dict]:
    """Worker: fit one fusion model on the training episodes' states (`FitContext.held_out` left out);
    returns its state dict and its figures: the training loss and (state, formula) accuracy, its
    agreement with the main policy on the training and on the held-out states (`agreement`), and the
    fit's wall time in seconds."""
    data: FitContext = worker_context()
    device = data.targets.device
    model = job.model.to(device)
    idx = torch.tensor(job.aux_index, device=device)
    aux_probs, z = data.aux_probs[:, idx], data.z if job.use_z else None
    train = ~data.held_out

    def part(mask: Tensor) -> tuple[Tensor, Tensor | None, Tensor]:
        return aux_probs[mask], None if z is None else z[mask], data.targets[mask]

    fit_aux, fit_z, fit_targets = part(train)
    if job.attacked:  # the attacked copies of the training states, with their clean labels
        adv_aux, adv_z = data.attacked
        fit_aux = torch.cat([fit_aux, adv_aux[train][:, idx]])
        fit_z = None if fit_z is None else torch.cat([fit_z, adv_z[train]])
        fit_targets = fit_targets.repeat(2)
    start = time.perf_counter()
    result = fit_fusion(model, fit_aux, fit_z, fit_targets, job.config, job.loss)
    seconds = time.perf_counter() - start
    model.eval()
    seen, held = agreement(model, *part(train)), agreement(model, *part(data.held_out))
    info = {"loss": result.loss, "accuracy": result.accuracy, "train_agreement": seen["agreement"],
            "held_out_agreement": held["agreement"], "seconds": seconds}
    if "formulas" in seen:
        info["formula_agreement"] = {"train": seen["formulas"], "held_out": held["formulas"]}
    return {k: v.cpu() for k, v in model.state_dict().items()}, info


@dataclass(frozen=True)
class DistillJob:
    """The distilled student of the main policy: its network (built, not yet trained nor loaded), spec,
    config and artifact."""

    student: nn.Module
    spec: dict[str, Any]
    config: DistillConfig
    artifact: Artifact


@dataclass(frozen=True)
class MethodAssembly:
    """The methods the file asks for, in report order, built but not fitted: every fusion model and the
    distilled student are freshly initialised networks, each with the artifact its weights belong in.
    `build_methods` loads or fits them (the study); `runtime.api.load_policy` loads them or fails."""

    methods: list[MethodSpec]
    fits: list[FitJob]
    """The fusion models (MLP fusion, KPR per level, the no-state ablation, ``kpr_at``, ``kpr_members``), in
    method order."""
    distillation: DistillJob | None

    def fit_of(self, method: MethodSpec) -> FitJob | None:
        """The fusion model ``method``'s decisions read; None for a policy, the ensemble, the student."""
        return next((job for job in self.fits if job.artifact.path.stem == method.key), None)


def assemble_methods(plan: StudyPlan, policies: Policies, data_key: list, obs_shape: tuple[int, ...], vae: nn.Module,
                     vae_key: str, device: str) -> MethodAssembly:
    """Every compared method of the file, its networks on ``device``, keyed as the study keys them.

    Args:
        plan: the replicate's plan (its seed, budget, levels; its ``device`` is part of the keys).
        policies: the bound policies (`train_policies`).
        data_key: the fusion data's key (`runtime.study.data.fusion_data_key`).
        obs_shape: one stored observation's shape (the fusion data's ``obs.shape[1:]``).
        vae: the state encoder (`runtime.study.data.state_encoder_model`), read by KPR's state node.
        vae_key: its artifact's file name (part of the KPR models' keys).
        device: where the deciders compute.
    """
    b, exp = plan.budget, plan.exp
    n_actions, aux_names = plan.adapter.n_actions, list(plan.aux_names)
    aux = {n: p.net.to(device) for n, p in policies.aux.items()}
    main_net = policies.main.net.to(device)
    fits: list[FitJob] = []

    def fit_job(name: str, make: Callable[..., nn.Module], spec: dict[str, Any], tasks: list[str], use_z: bool,
                loss: Callable, inputs: list, attacked: bool = False, ensemble_leaf: bool = False) -> FitJob:
        config = dataclasses.replace(b.fusion, seed=plan.seed_of(name, "fit"))
        columns = [len(aux_names)] * ensemble_leaf + [aux_names.index(t) for t in tasks]
        job = FitJob(name=name, model=make(**spec), spec=spec, aux_index=columns,
                     use_z=use_z, loss=loss, config=config,
                     artifact=plan.store.artifact("fusion", name, [data_key, spec, config, SPLIT, *inputs]),
                     attacked=attacked)
        fits.append(job)
        return job

    methods = [MethodSpec("main", None, PolicyMethod("main", main_net), policies.main.key)]
    seeds = [main_net, *(m.net.to(device) for m in policies.members)]
    seeds_key = stable_hash([policies.main.key, *(m.key for m in policies.members)])
    if "ensemble" in exp.methods:
        methods.append(MethodSpec("ensemble", None, EnsembleMethod("ensemble", seeds), seeds_key))
    if "adversarial" in exp.methods:
        methods.append(MethodSpec("adversarial", None, PolicyMethod("adversarial", policies.adversarial.net.to(device)),
                                  policies.adversarial.key))
    distillation = None
    if "distillation" in exp.methods:
        main_policy = plan.program.main.policy
        learner = main_policy.learner if isinstance(main_policy, ir.TrainSource) else plan.adapter.default_learner
        # A rule-based teacher is distilled into the network a trained main policy would have.
        spec = policies.main.spec or b.preset(learner).network_spec(tuple(obs_shape), n_actions)
        epochs = b.fusion.epochs if b.distillation_epochs is None else b.distillation_epochs
        config = DistillConfig(temperature=TEMPERATURE[learner], epochs=epochs, batch_size=b.fusion.batch_size,
                               lr=b.fusion.lr, seed=plan.seed_of("distillation"))
        artifact = plan.store.artifact("fusion", "distillation", [data_key, spec, config, SPLIT])
        distillation = DistillJob(student=build_network(spec).to(device), spec=spec, config=config, artifact=artifact)
        methods.append(MethodSpec("distillation", None, PolicyMethod("distillation", distillation.student),
                                  artifact.path.stem))
    last = plan.levels[-1]
    if "mlp_fusion" in exp.methods:
        spec = {"n_aux": len(last.tasks), "n_actions": n_actions, "hidden": list(b.mlp_hidden),
                "seed": plan.seed_of("mlp")}
        job = fit_job("mlp_fusion", MLPFusion, spec, list(last.tasks), False, F.cross_entropy,
                      [[policies.aux[t].key for t in last.tasks]])
        methods.append(MethodSpec("mlp_fusion", last.name,
                                  MLPFusionMethod("mlp_fusion", [aux[t] for t in last.tasks], job.model), job.artifact.path.stem))
    kpr_models = [("kpr", rs, True) for rs in plan.levels] + [("kpr_no_state", last, False)] \
        if "kpr" in exp.methods else []
    if "kpr_at" in exp.methods:
        kpr_models += [("kpr_at", rs, True) for rs in plan.levels]
    if "kpr_members" in exp.methods:
        kpr_models += [("kpr_members", rs, False) for rs in plan.levels]
    ensemble_leaf = MeanPolicy(seeds)
    for method, rs, use_state in kpr_models:
        attacked, members = method == "kpr_at", method == "kpr_members"
        name = {"kpr": f"kpr-{rs.ident}", "kpr_no_state": f"kpr-{rs.ident}-no-state", "kpr_at": f"kpr_at-{rs.ident}",
                "kpr_members": f"kpr_members-{rs.ident}"}[method]
        tasks = list(rs.tasks)
        graphs = [f.graph for f in rs.formulas]
        spec = {"n_actions": n_actions, "task_names": [plan.program.main.name, *tasks],
                "formulas": [f.text for f in rs.formulas], "latent_dim": b.latent_dim if use_state else None,
                "use_state_node": use_state, "hidden": list(b.kpr_hidden), "seeds_k": b.kpr_seeds,
                "heads": b.kpr_heads,
                **({"main_leaf": True, "leaf_dropout": MEMBERS_DROPOUT} if members else {}),
                # kpr_at starts from KPR's initialisation: its attacked training states are all that differs
                "seed": plan.seed_of(f"kpr-{rs.ident}" if attacked else name)}
        job = fit_job(name, lambda formulas, **kw: KPRNet(graphs=graphs, **kw), spec, tasks, use_state,
                      fusion_loss, [[policies.aux[t].key for t in tasks], vae_key if use_state else None,
                                    *([attack_spec(plan, policies)] if attacked else []),
                                    *([seeds_key] if members else [])], attacked, ensemble_leaf=members)
        leaves = [ensemble_leaf] * members + [aux[t] for t in tasks]
        decider = KPRMethod(name, leaves, job.model, vae if use_state else None)
        methods.append(MethodSpec(method, rs.name, decider, job.artifact.path.stem, draw=rs.draw))
    return MethodAssembly(methods=methods, fits=fits, distillation=distillation)


def build_methods(plan: StudyPlan, policies: Policies, data: FusionData, encoder: StateEncoder
                  ) -> tuple[list[MethodSpec], dict[str, dict]]:
    """The methods the file asks for, in report order (`assemble_methods`), every fitted model loaded
    where stored and fitted where not, and what each fitted model reached in training."""
    b, device = plan.budget, plan.device
    built = assemble_methods(plan, policies, data.key, tuple(data.obs.shape[1:]), encoder.vae, encoder.key, device)
    fits = built.fits
    training: dict[str, dict] = {"fusion_data": data.info, "vae": encoder.info}
    if built.distillation is not None:
        student = built.distillation

        def build_student() -> dict:
            held_out = data.held_out
            trained, info = distill(policies.main.net, student.spec, data.obs[~held_out], student.config,
                                    unit=data.unit)
            student.student.load_state_dict(trained.state_dict())
            agree = float("nan")  # no held-out episode (a single fusion-data episode)
            if held_out.any():
                with torch.no_grad():
                    decided = torch.cat([trained(c).argmax(dim=1) for c in data.chunks(held_out)])
                agree = float((decided == data.targets[held_out]).float().mean())
            return {**info, "train_agreement": info["accuracy"], "held_out_agreement": agree}

        training["distillation"] = plan.store.get_or_create(
            student.artifact, build_student,
            lambda meta: checkpoint_bytes(student.student, student.spec, meta),
            lambda path: load_into(path, student.student, student.spec))
        freeze(student.student)

    for job in fits:  # reused where stored; what is missing is fitted below
        info = plan.store.load(job.artifact, lambda path, job=job: load_into(path, job.model, job.spec))
        if info is not None:
            training[job.name] = info
    todo = [j for j in fits if j.name not in training]
    with Progress(len(todo), "fitting fusion models") as progress:
        def fitted(job: FitJob, result: tuple[dict, dict]) -> None:
            state_dict, training[job.name] = result
            job.model.load_state_dict(state_dict)
            job.artifact.publish(checkpoint_bytes(job.model, job.spec, training[job.name]))
            progress.update(job.name)

        aux_probs = data.aux_probs
        if any(len(plan.aux_names) in j.aux_index for j in todo):  # the ensemble's mean as one more column
            leaf = next(m.decider.aux[0] for m in built.methods if m.method == "kpr_members")
            with torch.no_grad():
                mean = torch.cat([aux_distributions([leaf], c) for c in data.chunks()])
            aux_probs = torch.cat([aux_probs, mean], dim=1)
        context = FitContext(aux_probs=aux_probs, z=encoder.z, targets=data.targets, held_out=data.held_out,
                             attacked=attacked_states(plan, policies, data, encoder) if any(j.attacked for j in todo)
                             else None)
        plan.executor.run(_fit, todo, b.train_workers if device == "cpu" else 1, fitted, context)
    for job in fits:
        freeze(job.model.to(device))
    return built.methods, training
