"""Knowledge levels drawn at random (`kprlang.levels`, `rules NAME = sample(BASE, ...)`)."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import ROOT, program_of
from kprlang import compile_text, levels
from kprlang.levels import SampleError, draw_subsets

HEAD = '''env goalgrid
main TM "m" { reward = 10 * reach(color=orange) - 1 }
task T1 "a" { reward = reach(shape=star) }
task T2 "b" { reward = reach(shape=diamond) }
task T3 "c" { reward = reach(letter=T) }
rules high { r1: TM -> T1  r2: TM -> T2 | !T3  r3: TM -> T3  r4: TM -> T1 | T2 }
'''

formula_tasks = st.lists(st.frozensets(st.sampled_from("ABCDEFG"), min_size=1, max_size=3), min_size=1, max_size=9)


@settings(max_examples=200, deadline=None)
@given(formula_tasks, st.integers(1, 4), st.integers(1, 7) | st.none(), st.integers(1, 6), st.integers(0, 2**31 - 2))
def test_draws_are_distinct_subsets_of_the_asked_size_or_an_error_says_why(ft, k, tasks, draws, seed):
    fits = [c for c in itertools.combinations(range(len(ft)), k)
            if tasks is None or len(frozenset().union(*(ft[i] for i in c))) == tasks]
    if k > len(ft) or len(fits) < draws:
        with pytest.raises(SampleError):
            draw_subsets(ft, k, tasks, draws, seed)
        return
    got = draw_subsets(ft, k, tasks, draws, seed)
    assert len(got) == draws == len(set(got))
    assert all(c in fits for c in got)  # sorted index tuples of k formulas that mention `tasks` tasks
    assert got == draw_subsets(ft, k, tasks, draws, seed)  # a function of the seed


def test_every_subset_that_meets_the_size_can_be_drawn():
    ft = [frozenset("A"), frozenset("B"), frozenset("AB"), frozenset("C")]
    fits = {c for c in itertools.combinations(range(4), 2) if len(frozenset().union(*(ft[i] for i in c))) == 2}
    seen = {c for seed in range(200) for c in draw_subsets(ft, 2, 2, 1, seed)}
    assert seen == fits == {(0, 1), (0, 2), (0, 3), (1, 2), (1, 3)}


def test_random_subsets_past_the_enumeration_limit_meet_the_size(monkeypatch):
    monkeypatch.setattr(levels, "ENUMERATION_LIMIT", 0)
    ft = [frozenset({i % 5, (i + 1) % 5}) for i in range(40)]
    got = draw_subsets(ft, 2, 3, 6, seed=7)
    assert len(set(got)) == 6 and all(len(ft[a] | ft[b]) == 3 for a, b in got)
    with pytest.raises(SampleError, match="distinct ones"):
        draw_subsets(ft, 2, 9, 1, seed=7)


def test_goalgrid_levels_are_the_documented_draws():
    """Draws use `random.random` alone, whose sequence Python guarantees: these are the same on every
    machine and version (a change here changes every study's lower levels)."""
    program = program_of(ROOT / "knowledge" / "goalgrid.kpr")
    low, moderate = program.rule_sets["low"], program.rule_sets["moderate"]
    assert low.draws == (("r3", "r9"), ("r5", "r9"), ("r7", "r9"))
    assert moderate.draws == (("r2", "r4", "r6", "r10", "r12"), ("r3", "r6", "r7", "r11", "r12"),
                              ("r4", "r5", "r8", "r9", "r10"))
    for level, (n_formulas, n_tasks) in ((low, (2, 4)), (moderate, (5, 11))):
        drawn = level.drawn()
        assert [d.draw for d in drawn] == [0, 1, 2] and all(d.name == level.name for d in drawn)
        assert all(len(d.formulas) == n_formulas and len(d.tasks) == n_tasks for d in drawn)
        assert all(set(d.tasks) <= set(level.tasks) for d in drawn)
    assert program.rule_sets["high"].drawn() == (program.rule_sets["high"],)


def test_a_sampled_level_is_a_rule_set_a_study_can_name():
    r = compile_text(HEAD + "rules low = sample(high, formulas = 2, tasks = 2, draws = 3, seed = 1)\n"
                     "experiment { levels = [low, high] }\n", "t.kpr")
    assert not [d for d in r.diagnostics if d.severity == "error"]
    low = r.program.rule_sets["low"]
    assert low.sample.model_dump() == {"base": "high", "formulas": 2, "tasks": 2, "draws": 3, "seed": 1}
    assert r.program.experiment.levels == ("low", "high")
    assert [f.name for f in low.formulas] == sorted({n for d in low.draws for n in d}, key=lambda n: int(n[1:]))


@pytest.mark.parametrize("decl, message", [
    ("sample(high, formulas = 2, tasks = 9)", "no subset of 2 formulas mentions 9 tasks in all (they mention 2, 3)"),
    ("sample(high, formulas = 5)", "the base has 4 formulas; cannot draw 5"),
    ("sample(high, formulas = 1, draws = 5)", "there are 4 subsets of 1 formula, fewer than draws = 5"),
    ("sample(high, tasks = 2)", "sample needs `formulas = n`, the formulas in each draw"),
    ("sample(formulas = 2)", "sample takes one rule set name, then named arguments"),
    ("sample(low, formulas = 1)", "rule set 'low' is itself sampled"),
])
def test_a_level_that_cannot_be_drawn_is_e117(decl, message):
    text = HEAD + "rules low = sample(high, formulas = 1, draws = 2)\nrules x = " + decl + "\n"
    (d,) = [d for d in compile_text(text, "t.kpr").diagnostics if d.severity == "error"]
    assert d.code == "E117" and d.message.endswith(message) and d.span.line == 8
