"""Stage 5: what each formula does (`kprlang.formulas` defines the figures and the diagnostics drawn
from them).

For every fitted KPR network, on at most `STATES` states of the fusion data's held-out episodes
(`runtime.study.data.held_out_episodes`; the same seeded subset for every network): each formula
policy's agreement with the main policy's action, how often the vote (eq. 8) keeps it, and, once each
of the study's attacks has perturbed the states against the main policy (``target = main``, the study's
eps), how often the vote keeps it, how often its action flips, and what leaving it out of the vote does
to the vote's agreement with the main policy's clean action. State-level figures, no episode is run:
the attacked return of each leave-one-out vote would need a full evaluation per formula.

The figures are stored as one artifact per network (``fusion/formulas-<key>.json``), keyed by the
network, the states, the attacks and their settings.
"""

from __future__ import annotations

import json
import logging

import torch
from torch import Tensor

from kprlang import ir, registry
from kprlang.formulas import FormulaFigures, LevelFigures
from runtime.attacks import ATTACKS, make_attack
from runtime.policy.bind import RulePolicy
from runtime.fusion.vote import entropy, vote
from runtime.fusion.methods import KPRMethod
from runtime.study.data import FusionData
from runtime.study.models import MethodSpec
from runtime.study.plan import StudyPlan
from runtime.study.policies import Policies

log = logging.getLogger("kprc.study")

STATES = 512
"""At most this many held-out states are measured (a seeded subset): an attack on each costs what an
evaluation step does."""


def _kept(probs: Tensor, k: int) -> Tensor:
    """``(B, F)`` bool: the formulas the vote of eq. 8 keeps (its ``k`` lowest entropies, ties to the lower
    index, exactly as `runtime.fusion.vote.vote` keeps them)."""
    order = entropy(probs).sort(dim=1, stable=True).indices[:, :min(k, probs.shape[1])]
    return torch.zeros(probs.shape[:2], dtype=torch.bool, device=probs.device).scatter_(1, order, True)


def _without(probs: Tensor, k: int, targets: Tensor, decided: Tensor) -> tuple[list[float], list[float]]:
    """Per formula ``f``: the agreement with ``targets`` of the vote over every formula but ``f``, minus
    that of ``decided`` (the full vote), and its paired standard error over states."""
    gains, ses = [], []
    full = (decided == targets).float()
    for f in range(probs.shape[1]):
        rest = torch.cat([probs[:, :f], probs[:, f + 1:]], dim=1)
        if rest.shape[1] == 0:
            gains.append(0.0)
            ses.append(0.0)
            continue
        diff = (vote(rest, k)[1] == targets).float() - full
        gains.append(float(diff.mean()))
        ses.append(float(diff.std(unbiased=True) / len(diff) ** 0.5) if len(diff) > 1 else 0.0)
    return gains, ses


def measure(method: MethodSpec, formulas: list[tuple[str, str]], seed: int, x: Tensor, targets: Tensor,
            attacked: dict[str, tuple[Tensor, Tensor]], train_agreement: dict) -> LevelFigures:
    """`LevelFigures` of the KPR network of ``method`` on the clean states ``x`` ``(B, *obs)`` (labels
    ``targets`` ``(B,)``) and on each attack's perturbed copies (``attacked[a] = (x_adv, main's flips)``).
    ``formulas``: (name, text) in the network's formula order; ``train_agreement``: the fit's
    `runtime.study.models.agreement` figures on the training states."""
    decider: KPRMethod = method.decider
    with torch.no_grad():
        clean = decider.formula_probs(x)
        decided = vote(clean, decider.k)[1]
        acts = clean.argmax(dim=-1)
        per_attack = {}
        for a, (x_adv, _) in attacked.items():
            probs = decider.formula_probs(x_adv)
            moved = vote(probs, decider.k)[1]
            per_attack[a] = (probs, moved, _without(probs, decider.k, targets, moved))
    kept = _kept(clean, decider.k).float().mean(dim=0)
    agree = (acts == targets.unsqueeze(1)).float().mean(dim=0)
    rows = []
    for i, (name, text) in enumerate(formulas):
        rows.append(FormulaFigures(
            name=name, text=text, train_agreement=train_agreement["formulas"][i], agreement=float(agree[i]),
            kept=float(kept[i]),
            kept_attacked={a: float(_kept(p, decider.k)[:, i].float().mean()) for a, (p, _, _) in per_attack.items()},
            flips={a: float((p[:, i].argmax(dim=-1) != acts[:, i]).float().mean()) for a, (p, _, _) in per_attack.items()},
            without={a: w[0][i] for a, (_, _, w) in per_attack.items()},
            without_se={a: w[1][i] for a, (_, _, w) in per_attack.items()}))
    return LevelFigures(
        method=method.method, level=method.level, draw=method.draw, seed=seed, states=len(targets),
        vote_train_agreement=train_agreement["agreement"], vote_agreement=float((decided == targets).float().mean()),
        vote_agreement_attacked={a: float((m == targets).float().mean()) for a, (_, m, _) in per_attack.items()},
        main_flips={a: flips for a, (_, flips) in attacked.items()}, formulas=tuple(rows))


def diagnose_formulas(plan: StudyPlan, policies: Policies, data: FusionData, methods: list[MethodSpec],
                      training: dict[str, dict]) -> list[LevelFigures]:
    """`LevelFigures` of every KPR network of ``methods`` (each whose decider is a `KPRMethod`: the paper's
    ``kpr``, ``kpr_no_state``, ``kpr_at``), in method order, loaded where stored.
    ``training``: the fitted models' figures (`runtime.study.models.build_methods`), by model name."""
    measured = [m for m in methods if isinstance(m.decider, KPRMethod)]
    if not measured or not bool(data.held_out.any()):
        if measured:
            log.info("formula figures: no held-out episode (a single fusion-data episode): none measured")
        return []
    held = torch.nonzero(data.held_out).squeeze(1)
    generator = torch.Generator().manual_seed(plan.seed_of("formula-figures"))
    chosen = held[torch.randperm(len(held), generator=generator)[:STATES].to(held.device)].sort().values
    main = policies.main.net.to(plan.device)
    attacks = [a for a in plan.exp.attacks if a in ATTACKS  # the per-step attacks (no director is trained here)
               and not (registry.ATTACKS[a].gradient and isinstance(main, RulePolicy))]
    levels = {rs.ident: rs for rs in plan.levels}
    targets = data.targets[chosen]
    prepared: list[tuple[Tensor, dict[str, tuple[Tensor, float]]]] = []

    def states() -> tuple[Tensor, dict[str, tuple[Tensor, float]]]:
        """The clean states and each attack's perturbed copies with the main policy's flip rate, made
        once for every network (and only when one is not stored)."""
        if not prepared:
            x = data.unit(data.obs[chosen])
            attacked = {}
            for a in attacks:
                g = torch.Generator(device=plan.device).manual_seed(plan.seed_of("formula-figures", a))
                x_adv = make_attack(a, plan.exp.eps, g, plan.eval_attacks)(main, x)
                with torch.no_grad():
                    attacked[a] = (x_adv, float((main(x_adv).argmax(dim=1) != main(x).argmax(dim=1)).float().mean()))
            prepared.append((x, attacked))
        return prepared[0]

    out: list[LevelFigures] = []
    for m in measured:
        rs = levels[f"{m.level}-{m.draw}" if m.draw is not None else m.level]
        fitted = training[m.key.rsplit("-", 1)[0]]  # the key is the artifact's stem, `<name>-<hash>`
        fit = {"agreement": fitted["train_agreement"], "formulas": fitted["formula_agreement"]["train"]}
        key = [m.key, chosen.tolist(), attacks, [plan.eval_attacks.of(a) for a in attacks], plan.exp.eps,
               plan.seed_of("formula-figures")]
        artifact = plan.store.artifact("fusion", "formulas", key, suffix="json")

        def build(m: MethodSpec = m, rs: ir.RuleSet = rs, fit: dict = fit) -> LevelFigures:
            x, attacked = states()
            return measure(m, [(f.name, f.text) for f in rs.formulas], plan.seed, x, targets, attacked, fit)

        figures = plan.store.get_or_create(artifact, build, lambda f: f.model_dump_json().encode(),
                                           lambda path: LevelFigures.model_validate(json.loads(path.read_text())))
        out.append(figures)
        log.info("formula figures, %s %s: vote agreement %.0f%% held out (%.0f%% train) on %d states", m.method,
                 rs.ident, 100 * figures.vote_agreement, 100 * figures.vote_train_agreement, figures.states)
    return out


__all__ = ["STATES", "diagnose_formulas", "measure"]
