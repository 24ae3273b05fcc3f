"""The checker's lints over formulas and tasks, each a small registered class beside its code.

`kprlang.check` resolves the file first (names, types, the IR) and, for each rule set, the logic of
its well-formed formulas: `rule_set_logic` evaluates each formula's truth table once (`kprlang.logic`,
within `FORMULA_BUDGET` and the file's `FILE_BUDGET`) and classifies it (a tautology, a contradiction
under the main task, a duplicate of an earlier formula, or contingent). The lints then read those
`Facts` and report; each is testable alone (``lint(facts, report)``) and is one entry of `LINTS`. What
a code means to a user (its summary, its explanation) is its `kprlang.rules.Rule`; suppression (``# noqa: CODE``,
``# kprc: allow CODE``) applies to every code alike (`kprlang.diagnostics.suppressed`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Callable, ClassVar, Literal

from kprlang import ast, logic
from kprlang.ast import Span
from kprlang.diagnostics import Label

SUBSUMPTION_BUDGET = 1 << 30
"""W204 compares every pair of a rule set's formulas over all the k tasks they mention: (n^2 + s) * 2^k
bit operations for n formulas of s nodes in all. Rule sets above this budget are not checked for
subsumption (duplicates still are)."""

FORMULA_BUDGET = 1 << 29
"""E111, W202 and W203 evaluate a formula of s nodes over its k tasks: s * 2^k bit operations, and up
to that many bits held at once (64 MiB). A formula above it is not linted, like one over more than
`logic.MAX_VARS` tasks."""

FILE_BUDGET = 1 << 33
"""What the per-formula lints of one file may spend in all (about 0.1 s); formulas past it are not
linted."""

Verdict = Literal["unlinted", "tautology", "contradicts_main", "never", "duplicate", "contingent"]


@dataclass(frozen=True)
class FormulaLogic:
    """One well-formed formula (every task it names is declared) and what its truth table says."""

    decl: ast.FormulaDecl
    tasks: tuple[str, ...]
    """The tasks it names, in order of first appearance."""
    size: int
    """Its nodes (tasks and operators)."""
    verdict: Verdict
    """``unlinted``: past a budget or over more than `logic.MAX_VARS` tasks; ``never``: false
    everywhere; ``contradicts_main``: false wherever the main task holds; ``duplicate``: the table of an
    earlier contingent formula over the same tasks (`duplicate_of`)."""
    table: int | None = None
    """Its truth table (`kprlang.logic.table`) over `RuleSetLogic.shared`, or its own sorted tasks."""
    duplicate_of: ast.FormulaDecl | None = None


@dataclass(frozen=True)
class RuleSetLogic:
    """A rule set's well-formed formulas, in order, with their verdicts."""

    formulas: tuple[FormulaLogic, ...]
    shared: tuple[str, ...] | None
    """All the rule set's tasks, when W204 can afford to compare every pair: each table is then over
    these, made once for every lint; None: each over its formula's own tasks."""

    @property
    def contingent(self) -> list[FormulaLogic]:
        return [f for f in self.formulas if f.verdict == "contingent"]

    @cached_property
    def whole(self) -> Whole | None:
        """The rule set read as a whole (E123, W210, W211): every formula's table over all its tasks, when
        each formula was linted and they fit `SUBSUMPTION_BUDGET`; else None."""
        if not self.formulas or any(f.verdict == "unlinted" for f in self.formulas):
            return None
        variables = self.shared or tuple(sorted({task for f in self.formulas for task in f.tasks}))
        if self.shared is None and not subsumption_fits(len(self.formulas), sum(f.size for f in self.formulas),
                                                        len(variables)):
            return None
        tables = tuple(f.table if self.shared is not None else logic.table(f.decl.expr, variables)
                       for f in self.formulas)
        return Whole(variables, tables)


@dataclass(frozen=True)
class Whole:
    """A rule set's formulas over all its tasks (`RuleSetLogic.whole`)."""

    variables: tuple[str, ...]
    tables: tuple[int, ...]
    """Each formula's truth table over `variables`, in the rule set's order."""

    @property
    def conjunction(self) -> int:
        """Where every formula holds."""
        t = logic.full(len(self.variables))
        for x in self.tables:
            t &= x
        return t


@dataclass(frozen=True)
class Facts:
    """What resolution hands the lints."""

    main: str | None
    rule_sets: tuple[RuleSetLogic, ...]
    tasks: tuple[tuple[str, Span], ...]
    """Each auxiliary or main task declared without error, with its name's span."""
    mentioned: frozenset[str]
    """Every task any formula names, formulas with errors included."""


def subsumption_fits(n: int, size: int, k: int) -> bool:
    """Whether W204 may compare ``n`` formulas of ``size`` nodes in all over ``k`` tasks
    (`SUBSUMPTION_BUDGET`)."""
    return k <= logic.MAX_VARS and (n * n + size) << k <= SUBSUMPTION_BUDGET


def shared_variables(formulas: list[tuple[ast.FormulaDecl, tuple[str, ...], int]]) -> tuple[str, ...] | None:
    """All the tasks of a rule set's formulas (each with its tasks and size) when W204 can afford to
    compare them all, else None (`RuleSetLogic.shared`)."""
    everywhere = tuple(sorted({task for _, names, _ in formulas for task in names}))
    return everywhere if subsumption_fits(len(formulas), sum(size for *_, size in formulas), len(everywhere)) else None


def rule_set_logic(formulas: list[tuple[ast.FormulaDecl, tuple[str, ...], int]], main: str | None,
                   budget: list[int]) -> RuleSetLogic:
    """Each formula's table and verdict, the tables made once. ``formulas``: (declaration, tasks, size)
    of the rule set's well-formed formulas; ``budget``: ``[bit operations the file may still spend]``,
    drawn down here (a formula past it, or past `FORMULA_BUDGET`, is ``unlinted``)."""
    shared = shared_variables(formulas)
    canonical: dict[tuple[tuple[str, ...], int], ast.FormulaDecl] = {}
    out: list[FormulaLogic] = []
    for f, names, size in formulas:
        k = len(names)
        cost = size << k if k <= logic.MAX_VARS else None
        if cost is None or cost > FORMULA_BUDGET or cost > budget[0]:
            out.append(FormulaLogic(f, names, size, "unlinted"))
            continue
        budget[0] -= cost
        own = tuple(sorted(names))
        variables = own if shared is None else shared
        t = logic.table(f.expr, variables)
        verdict: Verdict = "contingent"
        other = None
        if t == logic.full(len(variables)):
            verdict = "tautology"
        elif main in names and logic.restrict(t, variables, main, True) == 0:
            verdict = "contradicts_main"
        elif t == 0:
            verdict = "never"
        elif (own, t) in canonical:  # the same tasks and the same table: equivalent
            verdict, other = "duplicate", canonical[(own, t)]
        else:
            canonical[(own, t)] = f
        out.append(FormulaLogic(f, names, size, verdict, t, other))
    return RuleSetLogic(tuple(out), shared)


Report = Callable[..., None]
"""``report(code, message, span, hint=None, labels=())`` (`kprlang.check`; ``labels``: secondary places,
`kprlang.diagnostics.Label`)."""


class Lint:
    """A rule over the resolved file: ``code`` (a key of `kprlang.rules.RULES`) and ``__call__``."""

    code: ClassVar[str]

    def __call__(self, facts: Facts, report: Report) -> None:
        raise NotImplementedError


LINTS: dict[str, Lint] = {}
"""Every lint by code, in the order `kprlang.check` runs them."""


def register(cls: type[Lint]) -> type[Lint]:
    LINTS[cls.code] = cls()
    return cls


@register
class FormulaWithoutMain(Lint):
    code = "W201"

    def __call__(self, facts: Facts, report: Report) -> None:
        if facts.main is None:
            return
        for rs in facts.rule_sets:
            for f in rs.formulas:
                if facts.main not in f.tasks:
                    report(self.code, f"formula '{f.decl.name.value}' does not mention the main task {facts.main}",
                           f.decl.expr.span, f"KPR formulas relate the auxiliary tasks to {facts.main}, as in "
                           f"`{facts.main} -> ...`")


@register
class Tautology(Lint):
    code = "W202"

    def __call__(self, facts: Facts, report: Report) -> None:
        for f in (f for rs in facts.rule_sets for f in rs.formulas if f.verdict == "tautology"):
            report(self.code, f"formula '{f.decl.name.value}' is a tautology: it holds whatever the tasks do",
                   f.decl.expr.span, "it carries no knowledge about the main task")


@register
class ContradictsMain(Lint):
    code = "E111"

    def __call__(self, facts: Facts, report: Report) -> None:
        for rs in facts.rule_sets:
            for f in rs.formulas:
                name = f.decl.name.value
                if f.verdict == "contradicts_main":
                    report(self.code, f"formula '{name}' cannot hold while {facts.main} holds", f.decl.expr.span,
                           f"under {facts.main} = true it is a contradiction; check the negations")
                elif f.verdict == "never":
                    report(self.code, f"formula '{name}' can never hold", f.decl.expr.span, None)


@register
class RuleSetContradiction(Lint):
    """Formulas of one rule set, each of which can hold, that cannot all hold while the main task does
    (E111 reports a formula that cannot hold alone). The set named is minimal (`logic.minimal_conflict`:
    leave any one out and the rest can hold with the main task), reported at its last formula with a
    label on each other one. Exact, over every task of the rule set, within `SUBSUMPTION_BUDGET`: a rule
    set past it (or with a formula past `FORMULA_BUDGET`) is not checked as a whole."""

    code = "E123"

    def __call__(self, facts: Facts, report: Report) -> None:
        for rs in facts.rule_sets:
            whole = rs.whole
            if (whole is None or len(rs.formulas) < 2
                    or any(f.verdict in ("contradicts_main", "never") for f in rs.formulas)):
                continue
            variables = whole.variables
            everything = logic.full(len(variables))
            mask = logic.restrict(everything, variables, facts.main, True) if facts.main in variables else everything
            conflict = logic.minimal_conflict(whole.tables, mask)
            if conflict is None:
                continue
            *others, last = (rs.formulas[i].decl for i in conflict)
            names = ", ".join(f"'{d.name.value}'" for d in others) + f" and '{last.name.value}'"
            under = f" while {facts.main} holds" if facts.main in variables else ""
            report(self.code, f"formulas {names} cannot all hold{under}", last.expr.span,
                   "KPR reads the formulas of a rule set together: drop or weaken one of them",
                   tuple(Label(span=d.expr.span, message=f"'{last.name.value}' contradicts this"
                               if len(others) == 1 else f"with the other marked formulas, '{last.name.value}' contradicts this") for d in others))


def _task_columns(facts: Facts):
    """Each rule set read as a whole (`RuleSetLogic.whole`) whose formulas hold together somewhere with
    the main task and not everywhere (a contradiction is E111's or E123's, a rule set of tautologies
    W202's): each of its tasks with the rows where its formulas hold (``t``), the rows where the task is
    true (``col``), the task's index and the rule set."""
    for rs in facts.rule_sets:
        whole = rs.whole
        if whole is None:
            continue
        t, k = whole.conjunction, len(whole.variables)
        under_main = logic.restrict(t, whole.variables, facts.main, True) if facts.main in whole.variables else t
        if under_main and t != logic.full(k):
            for i, task in enumerate(whole.variables):
                yield rs, task, i, t, logic.column(i, k)


def _report_task(report: Report, code: str, rs: RuleSetLogic, task: str, message: str, hint: str) -> None:
    """``message`` at the first formula of ``rs`` that mentions ``task``, a label on each other one."""
    first, *others = (f for f in rs.formulas if task in f.tasks)
    report(code, message, first.decl.expr.span, hint,
           tuple(Label(span=f.decl.expr.span, message=f"also mentions {task}") for f in others))


@register
class ForcedTask(Lint):
    """An auxiliary task whose value the rule set's formulas fix wherever they hold, whatever the main
    task does (``TM -> T1`` with ``!TM -> T1``): its policy's leaf is a constant in every graph. Exact,
    as E123."""

    code = "W210"

    def __call__(self, facts: Facts, report: Report) -> None:
        for rs, task, _, t, col in _task_columns(facts):
            value = "true" if t & ~col == 0 else "false" if t & col == 0 else None
            if value is not None and task != facts.main:  # a rule set `{ r: TM }` says only that TM holds
                _report_task(report, self.code, rs, task,
                             f"the formulas of this rule set make '{task}' {value} wherever they hold",
                             f"a task with one value carries no knowledge: read the formulas that mention {task} together")


@register
class IrrelevantTask(Lint):
    """A task the rule set's formulas, read together, do not depend on (``TM -> T1 | T3`` with
    ``TM -> T1 | !T3``: T3 cancels out), though some formula mentions it: the rows where it is true,
    shifted onto those where it is false, are the same. Exact, as E123."""

    code = "W211"

    def __call__(self, facts: Facts, report: Report) -> None:
        for rs, task, i, t, col in _task_columns(facts):
            if t & col and (t & col) >> (1 << i) == t & ~col:
                _report_task(report, self.code, rs, task,
                             f"'{task}' makes no difference to this rule set: its formulas hold, or not, alike "
                             f"whatever {task} does",
                             f"the formulas that mention {task} cancel out; drop it from them or say what was meant")


@register
class DuplicateFormula(Lint):
    code = "W203"

    def __call__(self, facts: Facts, report: Report) -> None:
        for f in (f for rs in facts.rule_sets for f in rs.formulas if f.verdict == "duplicate"):
            other = f.duplicate_of
            assert other is not None
            report(self.code, f"formula '{f.decl.name.value}' is equivalent to '{other.name.value}'", f.decl.expr.span,
                   f"'{other.name.value}' is on line {other.span.line}")


@register
class SubsumedFormula(Lint):
    """Within `SUBSUMPTION_BUDGET`: a contingent formula implied by another of its rule set (the first
    such is named)."""

    code = "W204"

    def __call__(self, facts: Facts, report: Report) -> None:
        for rs in facts.rule_sets:
            contingent = rs.contingent
            variables = tuple(sorted({task for f in contingent for task in f.tasks}))
            n, size = len(contingent), sum(f.size for f in contingent)
            if n < 2 or not subsumption_fits(n, size, len(variables)):
                continue
            tables = ([logic.table(f.decl.expr, variables) for f in contingent] if rs.shared is None
                      else [f.table for f in contingent])
            for j, fb in enumerate(contingent):
                for i, fa in enumerate(contingent):
                    if i != j and logic.implies(tables[i], tables[j]):
                        report(self.code, f"formula '{fb.decl.name.value}' is implied by '{fa.decl.name.value}'",
                               fb.decl.expr.span, f"'{fa.decl.name.value}' (line {fa.decl.span.line}) already says all of it")
                        break


@register
class UnusedTask(Lint):
    code = "W205"

    def __call__(self, facts: Facts, report: Report) -> None:
        for name, span in facts.tasks:
            if name != facts.main and name not in facts.mentioned:
                report(self.code, f"task '{name}' is used by no formula", span,
                       "KPR only reads auxiliary policies through formulas")
