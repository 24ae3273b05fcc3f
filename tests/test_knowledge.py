"""The shipped knowledge files compile cleanly and their graphs match the paper's appendices."""


import pytest

from conftest import ROOT, SAME_STUDY
from kprlang import compile_file

KNOWLEDGE = ROOT / "knowledge"


def _program(name: str):
    result = compile_file(KNOWLEDGE / f"{name}.kpr")
    assert result.diagnostics == (), [d.message for d in result.diagnostics]
    return result.program


def _counts(formula) -> tuple[int, int, int]:
    kinds = [d["kind"] for _, d in formula.graph.nodes(data=True)]
    return kinds.count("op"), kinds.count("task"), kinds.count("state")


@pytest.mark.parametrize("name", ["goalgrid", "roadrunner", "riverraid", "spaceinvaders", "foodcourt"])
def test_every_knowledge_file_checks_clean(name):
    _program(name)


def test_goalgrid_matches_appendix_a():
    p = _program("goalgrid")
    assert p.env.gym_id == "kpr/GoalGrid-v0" and p.env.n_actions == 4
    assert p.env.params == {"size": 7, "max_steps": 30}
    assert list(p.tasks) == [f"T{i}" for i in range(1, 18)]
    levels = {n: {(len(d.tasks), len(d.formulas)) for d in p.rule_sets[n].drawn()} for n in p.experiment.levels}
    assert levels == {"low": {(4, 2)}, "moderate": {(11, 5)}, "high": {(17, 12)}}  # every draw
    r10 = {f.name: f for f in p.rule_sets["high"].formulas}["r10"]
    assert r10.text == "TM -> (T2 | T3 | T4) & (T6 | T7 | T8)"
    assert _counts(r10) == (4, 7, 1)
    main = p.main.reward
    assert main.constant == -1
    assert [(t.coef, t.event.args) for t in main.event_terms] == [
        (10.0, {"color": "orange", "shape": "star", "letter": "T"}),
        (-10.0, {"color": "blue", "shape": "diamond", "letter": "O"}),
    ]
    assert str(p.tasks["T17"].reward).startswith("-10*reach(color=orange, shape=star, letter=T)")
    r9 = {f.name: f for f in p.rule_sets["high"].formulas}["r9"]
    assert _counts(r9) == (4, 3, 1)  # implies, and, not, not; TM, T9, T10


@pytest.mark.parametrize("name", ["riverraid", "spaceinvaders"])
def test_atari_six_task_files_match_appendix_b(name):
    p = _program(name)
    assert len(p.tasks) == 6 and len(p.rule_sets["paper"].formulas) == 12
    r1 = p.rule_sets["paper"].formulas[0]
    assert _counts(r1) == (2, 7, 1)  # implies + one flattened 6-ary and
    assert p.env.default_learner == "ppo"
    assert p.main.reward.event_terms[0].event.name == "score"


def test_roadrunner_matches_appendix_b():
    p = _program("roadrunner")
    (r1,) = p.rule_sets["paper"].formulas
    assert r1.text == "TM -> T1 & T2" and _counts(r1) == (2, 3, 1)
    assert p.env.n_actions == 18 and p.experiment.eps == 0.002


def test_foodcourt_matches_appendix_c():
    p = _program("foodcourt")
    assert len(p.tasks) == 12 and len(p.rule_sets["paper"].formulas) == 16
    f = {f.name: f for f in p.rule_sets["paper"].formulas}
    assert _counts(f["r5"]) == (4, 5, 1)  # implies, and, not, not; TM, T1, T4, T10, T12
    assert _counts(f["r16"]) == (2, 2, 1)
    assert p.env.n_actions == 7 and p.experiment.attacks == ("fgsm", "pgd", "square")


@pytest.mark.parametrize("copy, original", SAME_STUDY.items())
def test_a_study_under_other_attacks_is_its_originals_study(copy, original):
    """A `SAME_STUDY` file reuses its original's runs' policies and fusion models: its env, tasks and
    knowledge are the original's; only the experiment differs."""
    harsh = compile_file(ROOT / copy)
    assert harsh.diagnostics == (), [d.message for d in harsh.diagnostics]
    p, q = _program(original.removeprefix("knowledge/").removesuffix(".kpr")), harsh.program
    assert (q.env.params, str(q.main.reward), q.main.policy) == (p.env.params, str(p.main.reward), p.main.policy)
    assert {n: (str(t.reward), t.policy) for n, t in q.tasks.items()} == {n: (str(t.reward), t.policy) for n, t in p.tasks.items()}
    assert {n: [f.text for f in rs.formulas] for n, rs in q.rule_sets.items()} == \
        {n: [f.text for f in rs.formulas] for n, rs in p.rule_sets.items()}
    exp = q.experiment
    assert (exp.levels, exp.methods, exp.eps) == (p.experiment.levels, p.experiment.methods, p.experiment.eps)
    assert exp != p.experiment


def test_the_harsh_example_attacks_as_the_field_does():
    exp = compile_file(ROOT / "examples" / "harsh-protocol" / "goalgrid.kpr").program.experiment
    assert (exp.protocol, exp.attacks) == ("pgd50_restarts", ("fgsm", "pgd", "jitter", "square", "learned"))
