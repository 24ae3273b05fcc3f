"""The lints of `kprlang.lints`, each alone on facts a test writes by hand, and their registry."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from kprlang import ast, lints, logic
from kprlang.ast import Span
from kprlang.rules import RULES
from kprlang.parser import parse_text


def _formula(text: str, name: str = "f") -> ast.FormulaDecl:
    """The one formula of ``rules h { NAME: TEXT }``."""
    return parse_text(f"rules h {{ {name}: {text} }}\n").decls[0].formulas[0]


def _facts(*texts: str, main: str | None = "TM", tasks=(), mentioned=()) -> lints.Facts:
    decls = [_formula(t, f"f{i}") for i, t in enumerate(texts)]
    names = [tuple(dict.fromkeys(v.name for v in _variables(d.expr))) for d in decls]
    logic = lints.rule_set_logic([(d, n, 1) for d, n in zip(decls, names)], main, [lints.FILE_BUDGET])
    return lints.Facts(main=main, rule_sets=(logic,), tasks=tuple(tasks), mentioned=frozenset(mentioned))


def _variables(e: ast.Formula) -> list[ast.Var]:
    from kprlang.lower import walk

    return [n for n in walk(e) if isinstance(n, ast.Var)]


def _run(code: str, facts: lints.Facts) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    lints.LINTS[code](facts, lambda c, message, span, hint=None, labels=(): out.append((c, message)))
    return out


def test_every_lint_is_a_rule_and_registered_once():
    assert set(lints.LINTS) <= set(RULES)
    assert all(lint.code == code for code, lint in lints.LINTS.items())
    assert list(lints.LINTS) == ["W201", "W202", "E111", "E123", "W210", "W211", "W203", "W204", "W205"]


def test_verdicts_follow_the_truth_tables():
    verdicts = [f.verdict for f in _facts("TM -> T1 | !T1", "TM -> T1 & !T1", "T1 & !T1", "TM -> T1",
                                          "TM -> T1", "TM -> T2").rule_sets[0].formulas]
    assert verdicts == ["tautology", "contradicts_main", "never", "contingent", "duplicate", "contingent"]


def test_each_lint_alone():
    facts = _facts("TM -> T1 | !T1", "TM -> T1 & !T1", "T1 & T2", "TM -> T1 & T2", "TM -> T1",
                   tasks=[("T1", Span(file="x", line=1, col=1, end_line=1, end_col=3)),
                          ("T9", Span(file="x", line=2, col=1, end_line=2, end_col=3))], mentioned={"TM", "T1", "T2"})
    assert _run("W201", facts) == [("W201", "formula 'f2' does not mention the main task TM")]
    assert _run("W202", facts) == [("W202", "formula 'f0' is a tautology: it holds whatever the tasks do")]
    assert _run("E111", facts) == [("E111", "formula 'f1' cannot hold while TM holds")]
    assert _run("W203", facts) == []
    assert _run("W204", facts) == [("W204", "formula 'f3' is implied by 'f2'"), ("W204", "formula 'f4' is implied by 'f2'")]
    assert _run("W205", facts) == [("W205", "task 'T9' is used by no formula")]
    assert _run("W201", _facts("T1", main=None)) == []  # without a main task, nothing to mention


def test_a_formula_past_the_budget_is_not_linted():
    decl = _formula("TM -> T1 & !T1")
    logic = lints.rule_set_logic([(decl, ("TM", "T1"), 3)], "TM", [10])  # costs 3 << 2 = 12 bit operations
    assert [f.verdict for f in logic.formulas] == ["unlinted"]


def test_formulas_that_conflict_only_together_are_named_and_no_more():
    facts = _facts("TM -> A | B", "TM -> !A", "TM -> C", "TM -> !B")
    assert _run("E123", facts) == [("E123", "formulas 'f0', 'f1' and 'f3' cannot all hold while TM holds")]
    assert _run("E123", _facts("TM -> A | B", "TM -> !A", "TM -> C")) == []
    assert _run("E123", _facts("TM -> A", "!TM -> !A")) == []  # they hold together wherever TM does
    assert _run("E123", _facts("TM -> A", "TM -> B & !B")) == []  # f1 cannot hold alone: E111's, not this one's


def test_the_minimal_conflict_of_tables_written_by_hand():
    # three rows' worth of tables over 2 variables (4 rows, bit r = row r): a = 0b0011, b = 0b0101
    assert logic.minimal_conflict([0b0011, 0b1100, 0b0101], 0b1111) == [0, 1]  # a and not-a
    assert logic.minimal_conflict([0b0011, 0b0101, 0b0110], 0b1111) == [0, 1, 2]  # each pair meets, all three do not
    assert logic.minimal_conflict([0b0011, 0b0101], 0b1111) is None
    assert logic.minimal_conflict([0b0011, 0b0101], 0b1000) == [0]  # within the mask, a alone is empty


@given(st.lists(st.integers(0, 255), min_size=1, max_size=7), st.integers(1, 255))
def test_a_minimal_conflict_is_a_conflict_and_minimal(tables, mask):
    def together(indices):
        t = mask
        for i in indices:
            t &= tables[i]
        return t

    found = logic.minimal_conflict(tables, mask)
    if found is None:
        assert together(range(len(tables))) != 0
        return
    assert found == sorted(set(found)) and together(found) == 0
    assert all(together([j for j in found if j != i]) != 0 for i in found)


def test_a_task_the_formulas_fix_or_cancel_out_together():
    assert _run("W210", _facts("TM -> A", "!TM -> A")) == [
        ("W210", "the formulas of this rule set make 'A' true wherever they hold")]
    assert _run("W210", _facts("TM -> A", "TM -> B")) == []  # A and B hold under TM only: TM may be false
    assert _run("W211", _facts("TM -> A | B", "TM -> A | !B")) == [
        ("W211", "'B' makes no difference to this rule set: its formulas hold, or not, alike whatever B does")]
    assert _run("W211", _facts("TM -> A | B", "TM -> !B")) == []
    assert _run("W211", _facts("TM -> A", "TM -> !A")) == []  # a contradiction is E123's
