"""The study's answer in a few lines, computed from its `Results`: does knowledge make the policy more
robust? The console prints it at the end of `kprc run` and report.md opens with it.

For each target the headline sets the paper's KPR (the experiment's last level: the row every condition
evaluates) against the main policy and the best baseline (the best of the methods without formulas,
the main policy aside), by each method's interquartile mean over the study's attacks at its eps with
its stratified bootstrap interval over seeds (`runtime.report.stats`). The verdict reads the intervals: ahead
or behind where they do not overlap, level where they do; with one seed there is no interval and the
points alone are compared, which the line says. Every caveat that applies is listed beside it
(`caveats`): nothing here is written by hand.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from kprlang import ir, registry
from runtime.results import WORST, Aggregate, Results, Summary

MIN_EPISODES = 20
"""Fewer evaluation episodes a cell than this: the cells' standard errors are themselves unreliable."""

ONE_ACTION = 0.9
"""A policy whose greedy action is one action on at least this share of its states hardly reads its input:
an Atari PPO policy of a small budget can be one action everywhere (the main policy on its own games'
states, the fusion data; every other method on its benign evaluation decisions)."""

PRIOR_MARGIN = 0.01
"""A fitted model whose held-out agreement with the main policy is at most the prior's (always the training
states' most frequent action, `runtime.study.data.majority_agreement`) plus this learned nothing of its
decisions."""


@dataclass(frozen=True)
class Line:
    target: str
    kpr: Aggregate | None
    main: Aggregate | None
    baseline: Aggregate | None
    best_knowledge: Aggregate | None
    """The best row with formulas where it is not the paper's KPR (a beyond-paper variant, the ablation)."""


def _label(a: Aggregate, results: Results) -> str:
    return registry.METHODS[a.method].label_for(a.level, results.ensemble_size)


def _worst(results: Results, a: Aggregate, eps: float, target: str) -> Summary | None:
    """The worst-case row's summary (`runtime.results.WORST`) of ``a``'s method at ``eps`` and ``target``."""
    return next((s for s in results.summary if (s.method, s.level, s.attack, s.eps, s.target)
                 == (a.method, a.level, WORST, eps, target)), None)


def _value(a: Aggregate, seeds: int) -> str:
    return f"{a.iqm:.2f} [{a.ci_low:.2f}, {a.ci_high:.2f}]" if seeds > 1 else f"{a.iqm:.2f}"


def lines(results: Results, targets: tuple[str, ...], last_level: str | None) -> list[Line]:
    out = []
    for target in targets:
        aggs = [a for a in results.aggregates if a.target == target]
        knowledge = [a for a in aggs if registry.METHODS[a.method].knowledge]
        kpr = next((a for a in knowledge if a.method == "kpr" and a.level == last_level), None)
        main = next((a for a in aggs if a.method == "main"), None)
        others = [a for a in aggs if not registry.METHODS[a.method].knowledge and a.method != "main"]
        baseline = max(others, key=lambda a: a.iqm, default=None)
        rest = [a for a in knowledge if a is not kpr]
        best = max(rest, key=lambda a: a.iqm, default=None)
        out.append(Line(target=target, kpr=kpr, main=main, baseline=baseline,
                        best_knowledge=best if best is not None and (kpr is None or best.iqm > kpr.iqm) else None))
    return out


def verdict(a: Aggregate, b: Aggregate, seeds: int) -> str:
    """How ``a`` stands against ``b``: by the intervals over seeds, or by the points with one seed."""
    if seeds > 1:
        if a.ci_low > b.ci_high:
            return f"is ahead by {a.iqm - b.iqm:.2f}, the intervals apart"
        if a.ci_high < b.ci_low:
            return f"is behind by {b.iqm - a.iqm:.2f}, the intervals apart"
        return "is level with it: the intervals overlap"
    gap = a.iqm - b.iqm
    where = "ahead" if gap > 0 else "behind" if gap < 0 else "level"
    return f"is {where} by {abs(gap):.2f}, one seed: no interval"


def headline(results: Results, targets: tuple[str, ...], attacks: tuple[str, ...], eps: float,
             last_level: str | None) -> list[str]:
    """One line saying what was measured, then one per target (the console's and report.md's)."""
    seeds = len(results.seeds)
    score = {"normalized_return": "normalised return", "mean_return": "mean return"}.get(
        results.aggregates[0].score if results.aggregates else "", "score")
    head = (f"Does knowledge make the policy more robust? IQM of the {score} over {', '.join(attacks)} at eps "
            f"{eps:g}, {seeds} seed{'s' * (seeds > 1)}" + (", [95% bootstrap intervals over seeds]" if seeds > 1 else "") + ":")
    out = [head]
    for ln in lines(results, targets, last_level):
        if ln.kpr is None:
            first = ln.best_knowledge
            if first is None:
                out.append(f"  target = {ln.target}: no method with formulas was evaluated")
                continue
        else:
            first = ln.kpr
        parts = [f"{_label(first, results)} {_value(first, seeds)}"]
        if ln.main is not None:
            parts.append(f"main policy {_value(ln.main, seeds)}")
        if ln.baseline is not None:
            parts.append(f"best baseline {_label(ln.baseline, results)} {_value(ln.baseline, seeds)} "
                         f"({_label(first, results)} {verdict(first, ln.baseline, seeds)})")
        if ln.best_knowledge is not None and ln.best_knowledge is not first:
            parts.append(f"best with formulas {_label(ln.best_knowledge, results)} {_value(ln.best_knowledge, seeds)}")
        worst = [(a, w) for a in (first, ln.baseline) if a is not None
                 and (w := _worst(results, a, eps, ln.target)) is not None]
        if worst:  # what a defender must assume: per episode the lowest return over the attacks
            parts.append("worst case over the attacks " + ", ".join(
                f"{_label(a, results)} {w.mean:.2f}" + (f" [{w.ci_low:.2f}, {w.ci_high:.2f}]" if seeds > 1 else "")
                for a, w in worst))
        out.append(f"  target = {ln.target}: " + "; ".join(parts))
    return out


def caveats(results: Results, attacks: tuple[str, ...]) -> list[str]:
    """What limits the headline, each from the results: the budget, the score, the episodes, a main policy
    of (nearly) one action, other methods that play (nearly) one action benign, fitted models no better
    than the main policy's most frequent action, and methods that no attack moved (a constant action, or
    an attack that cannot reach the method)."""
    out = []
    if results.budget == "smoke":
        out.append("budget `smoke`: barely trained policies and attacks of a few steps, a check that every stage "
                   "runs, not a result")
    if results.aggregates and results.aggregates[0].score != "normalized_return":
        out.append("normalised return undefined (the main policy is not above the random policy benign in every "
                   "seed): raw returns are compared")
    if results.episodes < MIN_EPISODES:
        out.append(f"{results.episodes} evaluation episodes a cell (< {MIN_EPISODES}): standard errors over so few "
                   "episodes are rough")
    if len(results.seeds) == 1:
        out.append("one seed: no interval over seeds; a difference may be the seed's")
    for name, info in results.training.items():
        share = info.get("main_top_action_share", 0.0) if name.startswith("fusion_data") else 0.0
        if share >= ONE_ACTION:
            out.append(f"the main policy's greedy action is {info['main_top_action']} on {share:.0%} of the states "
                       f"of its own games ({name.replace('_', ' ')}): it hardly reads its input, so an attack has "
                       "little to move, and every method fitted to it learns a near-constant policy")
    out += _one_action_caveats(results)
    out += _prior_caveats(results.training)
    attacked = [r for r in results.rows if r.attack in attacks]
    unmoved = []
    for method, level in dict.fromkeys((r.method, r.level) for r in attacked):
        if all(r.flip_rate == 0.0 for r in attacked if (r.method, r.level) == (method, level)):
            unmoved.append(registry.METHODS[method].label_for(level, results.ensemble_size))
    if unmoved:
        out.append("no attack changed a single decision of " + ", ".join(unmoved)
                   + ": a policy that takes one action whatever it sees, or one the attacks cannot reach; its "
                   "robustness says nothing about knowledge")
    return out


def _one_action_caveats(results: Results) -> list[str]:
    """One caveat naming each method (the main policy aside: the fusion data's caveat reads its states) and
    seed whose benign cell took one action on at least `ONE_ACTION` of its decisions: its return hardly
    depends on what it sees, so an attack has nothing to move (the Atari `long` run's adversarial copy)."""
    named = dict.fromkeys(
        (registry.METHODS[r.method].label_for(r.level, results.ensemble_size), r.seed, r.top_action, r.top_action_share)
        for r in results.rows if r.attack == "none" and r.method != "main"
        and r.top_action_share is not None and r.top_action_share >= ONE_ACTION)
    if not named:
        return []
    seeds = len(results.seeds) > 1
    return [f"played greedily, one action on at least {ONE_ACTION:.0%} of the benign decisions of "
            + ", ".join(f"{label} {action} {share:.0%}" + (f" (seed {seed})" if seeds else "")
                        for label, seed, action, share in named)
            + ": a policy that hardly reads its input keeps its return under any attack, so its retention says "
            "nothing of robustness"]


def _prior_caveats(training: dict[str, dict]) -> list[str]:
    """One caveat per seed whose fitted models (the training entries with a held-out agreement) agree with
    the main policy on the held-out states no more often than its fusion data's prior does."""
    out = []
    for name, data in training.items():
        if not name.startswith("fusion_data") or "prior_agreement" not in data:
            continue
        suffix, prior = name[len("fusion_data"):], data["prior_agreement"]
        # sorted: the fits end in any order, and a rerun that reuses them must say the same
        stuck = sorted(model[:len(model) - len(suffix)] for model, info in training.items()
                       if model.endswith(suffix) and "held_out_agreement" in info
                       and info["held_out_agreement"] <= prior + PRIOR_MARGIN)
        if stuck:
            out.append(f"{', '.join(stuck)} agree with the main policy on no more held-out states than always taking "
                       f"{data['prior_action']} does ({prior:.1%}{suffix}): they learned its most frequent action, "
                       "not its decisions (underfitted, or the auxiliary policies carry nothing of them)")
    return out


def built_text(built: dict[str, int]) -> str:
    """What an invocation made, in words (`Results.built`)."""
    if not built:
        return "everything reused: nothing trained, fitted or evaluated (the run directory had it all)"
    names = {"policies": "policies trained", "fusion": "fusion artifacts fitted", "eval": "evaluation cells run"}
    order = [k for k in names if k in built] + sorted(k for k in built if k not in names)
    return "made " + ", ".join(f"{built[kind]} {names.get(kind, kind)}" for kind in order) + "; the rest reused"


def console(results: Results, program: ir.Program, run_dir: Path) -> list[str]:
    """The last lines of `kprc run`: where the report is, what was built, the headline, the caveats."""
    exp = program.experiment
    out = [f"report: {run_dir / 'report.md'} (results.json, figures/ beside it)", built_text(results.built)]
    out += headline(results, exp.targets, exp.attacks, exp.eps, exp.levels[-1] if exp.levels else None)
    out += [f"  caveat: {c}" for c in caveats(results, exp.attacks)]
    return out
