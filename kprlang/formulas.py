"""What each formula did in a finished run, told to its author: the run's figures per formula and the
diagnostics drawn from them (codes W301-W303, at the formula's ``file:line:col``).

`kprc run` measures, for every fitted KPR network (per knowledge level, per study seed), on the fusion
data's held-out episodes (`runtime.study.formulas`) and writes them to results.json as `LevelFigures`;
`formula_diagnostics` turns them into `Diagnostic` objects, which report.md lists ("Your formulas") and
``kprc check --run DIR FILE`` prints beside the compiler's, in every output format. This module reads
no torch: the figures are plain numbers.

The figures, all fractions of the held-out states (clean unless said):

* ``agreement``: the formula policy's argmax equals the main policy's action (eq. 7's label);
* ``kept``: the vote (eq. 8) keeps the formula among its ``k`` lowest-entropy outputs;
* ``kept_attacked[a]``, ``flips[a]``: kept, and its argmax changed, once attack ``a`` has perturbed the
  states against the main policy (``target = main``, the study's eps);
* ``without[a]``: the vote's agreement with the main policy's clean action on the attacked states when
  this formula is left out of the vote, minus the vote's with every formula (the network is not refitted:
  the other formulas' outputs do not depend on this one's, their graphs are pooled apart); ``without_se[a]``
  its standard error over states (paired).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from pydantic import BaseModel, ConfigDict, TypeAdapter, ValidationError

from kprlang import ir
from kprlang.compiler import Compiled
from kprlang.diagnostics import Diagnostic, suppressed

DISAGREES_BELOW = 0.5
"""W301: a formula policy that takes the main policy's action on fewer held-out states than this."""
NEVER_KEPT_BELOW = 0.02
"""W302: a formula the vote keeps on fewer held-out states than this, clean and under every attack."""
HURTS_ABOVE = 0.02
"""W303: leaving the formula out of the vote raises its attacked agreement by more than this, and by more
than two standard errors."""


class FormulaFigures(BaseModel):
    """One formula of a fitted KPR network: its figures on the held-out states (module docstring)."""

    model_config = ConfigDict(frozen=True)

    name: str
    text: str
    train_agreement: float
    agreement: float
    kept: float
    kept_attacked: dict[str, float]
    flips: dict[str, float]
    without: dict[str, float]
    without_se: dict[str, float]


class LevelFigures(BaseModel):
    """One fitted KPR network (a knowledge level, a draw of a sampled level, a study seed) on ``states``
    held-out states: the vote's figures and each formula's (`FormulaFigures`)."""

    model_config = ConfigDict(frozen=True)

    method: str
    """The `kprlang.registry.METHODS` key of the network measured (``kpr``: the paper's)."""
    level: str
    draw: int | None = None
    seed: int
    states: int
    vote_train_agreement: float
    vote_agreement: float
    vote_agreement_attacked: dict[str, float]
    """The vote's agreement with the main policy's clean action on the attacked states."""
    main_flips: dict[str, float]
    """How often the attack changed the main policy's own action (what the formulas are up against)."""
    formulas: tuple[FormulaFigures, ...]


class RunFigures(BaseModel):
    """What ``kprc check --run DIR`` reads of a finished run: which file it ran, and its `LevelFigures`."""

    model_config = ConfigDict(frozen=True)

    program: Path
    """The .kpr file the run was made from, absolute (results.json records it so; a relative path there
    is taken relative to the run directory)."""
    formulas: tuple[LevelFigures, ...]


class RunReadError(Exception):
    """A run directory whose figures cannot be read: its message names the path and the cause."""


def read_run(run_dir: str | Path) -> RunFigures:
    """The figures of the run in ``run_dir`` (its results.json, as `kprc run` writes it)."""
    path = Path(run_dir) / "results.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunReadError(f"{path} does not exist: is {run_dir} the --out of a finished `kprc run`?") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunReadError(f"{path} cannot be read: {e}") from None
    try:
        source = (data.get("source") or {}).get("program") or data["program"]
        figures = TypeAdapter(tuple[LevelFigures, ...]).validate_python(data.get("formulas", ()))
    except (AttributeError, KeyError, TypeError, ValidationError) as e:
        raise RunReadError(f"{path} is not a kprc run's results ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    program = Path(source)
    return RunFigures(program=(program if program.is_absolute() else Path(run_dir) / program).resolve(),
                      formulas=figures)


def with_run(compiled: Compiled, run: RunFigures, ignore: Iterable[str] = ()) -> tuple[Compiled, list[str]]:
    """``compiled`` with the run's formula diagnostics added when it is the file the run ran (suppressed
    like any warning: ``# noqa``, ``# kprc: allow``, ``ignore``), and the formulas edited since the run
    (`stale_formulas`); ``compiled`` as it is, and no name, for another file or one with errors."""
    if compiled.program is None or compiled.tree is None or Path(compiled.path).resolve() != run.program:
        return compiled, []
    found = suppressed(formula_diagnostics(run.formulas, compiled.program), compiled.tree.comments, ignore,
                       report_unused=False)
    diags = sorted((*compiled.diagnostics, *found), key=lambda d: (d.span.line, d.span.col, d.code))
    return compiled.model_copy(update={"diagnostics": tuple(diags)}), stale_formulas(run.formulas, compiled.program)


def _mean(values: Iterable[float]) -> float:
    values = list(values)
    return sum(values) / len(values)


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def formula_diagnostics(figures: Sequence[LevelFigures], program: ir.Program) -> list[Diagnostic]:
    """W301-W303 for the formulas of ``program`` that ``figures`` measured, at each formula's span in
    ``program``: one diagnostic per formula and code, naming every level where it holds. A formula is
    matched by its level's name, its own name and its text: one edited since the run is not reported
    (`stale_formulas` names them). Figures of the same formula across seeds and draws are averaged; a
    level measured by several KPR networks is reported from its first (the paper's ``kpr`` comes first)."""
    chosen: dict[str, str] = {}
    for f in figures:
        chosen.setdefault(f.level, f.method)
    per_formula: dict[tuple[str, str], list[FormulaFigures]] = {}
    for level in figures:
        if chosen[level.level] != level.method:
            continue
        for ff in level.formulas:
            per_formula.setdefault((level.level, ff.name), []).append(ff)
    found: dict[tuple[int, int, str], tuple[ir.Formula, list[str]]] = {}
    for (level, name), runs in per_formula.items():
        formula = _formula(program, level, name)
        if formula is None or formula.text != runs[0].text:
            continue
        where = f"{level}" + (f" ({len(runs)} fitted networks)" if len(runs) > 1 else "")
        for code, figure in _findings(runs).items():
            found.setdefault((formula.span.line, formula.span.col, code), (formula, []))[1].append(f"{figure} in {where}")
    out = [_diagnostic(code, formula, levels) for (_, _, code), (formula, levels) in found.items()]
    return sorted(out, key=lambda d: (d.span.line, d.span.col, d.code))


def _findings(runs: list[FormulaFigures]) -> dict[str, str]:
    """The codes one level's figures of a formula (over seeds and draws) raise, each with its figure."""
    attacks = list(runs[0].flips)
    out = {}
    agreement = _mean(r.agreement for r in runs)
    if agreement < DISAGREES_BELOW:
        out["W301"] = _pct(agreement)
    kept = _mean(r.kept for r in runs)
    kept_attacked = max((_mean(r.kept_attacked[a] for r in runs) for a in attacks), default=0.0)
    if kept < NEVER_KEPT_BELOW and kept_attacked < NEVER_KEPT_BELOW:
        out["W302"] = f"{_pct(kept)} (under attack at most {_pct(kept_attacked)})"
    gains = {a: (_mean(r.without[a] for r in runs), _mean(r.without_se[a] for r in runs)) for a in attacks}
    hurt = {a: g for a, (g, se) in gains.items() if g > HURTS_ABOVE and g > 2 * se}
    if hurt:
        out["W303"] = ", ".join(f"{a} +{100 * g:.1f} points" for a, g in hurt.items())
    return out


def _diagnostic(code: str, formula: ir.Formula, levels: list[str]) -> Diagnostic:
    """The diagnostic ``code`` at ``formula``; ``levels``: "<figure> in <level>" for each level where it holds."""
    listed = "; ".join(levels)
    if code == "W301":
        return Diagnostic(
            code=code, span=formula.span,
            message=f"formula {formula.name}'s policy takes the main policy's action on few held-out states: {listed}",
            hint="the tasks it names do not tell what the main task does here: check that it holds whenever the "
                 "main task does, or leave it out (`kprc explain W301`)")
    if code == "W302":
        return Diagnostic(
            code=code, span=formula.span,
            message=f"the vote almost never keeps formula {formula.name} on the held-out states: {listed}",
            hint="its policy is never among the most confident: it costs fitting time and changes no decision")
    return Diagnostic(
        code=code, span=formula.span,
        message=f"leaving formula {formula.name} out of the vote raises the vote's agreement with the main policy "
                f"under attack: {listed}",
        hint="under attack its policy pulls the vote away from the main task's action: it may hold only where "
             "the attacked auxiliary policies are wrong; try the level without it")


def stale_formulas(figures: Sequence[LevelFigures], program: ir.Program) -> list[str]:
    """``level.name`` of every measured formula that ``program`` no longer holds as it was run."""
    stale = []
    for level in figures:
        for ff in level.formulas:
            formula = _formula(program, level.level, ff.name)
            label = f"{level.level}.{ff.name}"
            if (formula is None or formula.text != ff.text) and label not in stale:
                stale.append(label)
    return stale


def _formula(program: ir.Program, level: str, name: str) -> ir.Formula | None:
    rs = program.rule_sets.get(level)
    return next((f for f in rs.formulas if f.name == name), None) if rs is not None else None


def formulas_table(figures: Sequence[LevelFigures]) -> str:
    """Markdown: one row per (level, formula), averaged over seeds and draws, of the first network
    measured per level (as `formula_diagnostics` reports it)."""
    if not figures:
        return ""
    attacks = list(figures[0].main_flips)
    chosen: dict[str, str] = {}
    for f in figures:
        chosen.setdefault(f.level, f.method)
    head = ["level", "formula", "agreement (train)", "agreement (held out)", "kept"]
    head += [f"{a}: kept / flips / without" for a in attacks]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    levels = [f for f in figures if chosen[f.level] == f.method]
    for level in dict.fromkeys(f.level for f in levels):
        mine = [f for f in levels if f.level == level]
        cells = [f"**{level}**", "vote", _pct(_mean(f.vote_train_agreement for f in mine)),
                 _pct(_mean(f.vote_agreement for f in mine)), ""]
        cells += [f"agreement {_pct(_mean(f.vote_agreement_attacked[a] for f in mine))} (main flips "
                  f"{_pct(_mean(f.main_flips[a] for f in mine))})" for a in attacks]
        lines.append("| " + " | ".join(cells) + " |")
        names = dict.fromkeys(ff.name for f in mine for ff in f.formulas)
        for name in names:
            runs = [ff for f in mine for ff in f.formulas if ff.name == name]
            cells = ["", f"{name}: `{runs[0].text}`", _pct(_mean(r.train_agreement for r in runs)),
                     _pct(_mean(r.agreement for r in runs)), _pct(_mean(r.kept for r in runs))]
            cells += [f"{_pct(_mean(r.kept_attacked[a] for r in runs))} / {_pct(_mean(r.flips[a] for r in runs))} / "
                      f"{100 * _mean(r.without[a] for r in runs):+.1f}" for a in attacks]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


__all__ = ["DISAGREES_BELOW", "HURTS_ABOVE", "NEVER_KEPT_BELOW", "FormulaFigures", "LevelFigures", "RunFigures",
           "RunReadError", "formula_diagnostics", "formulas_table", "read_run", "stale_formulas", "with_run"]
