"""What each formula does in a run (`runtime.study.formulas`, `kprlang.formulas`): the figures against
hand-computed values, the thresholds of W301-W303, ``kprc check --run``, and a shipped smoke run that
reports them."""

from __future__ import annotations

import contextlib
import json
import shutil
from pathlib import Path

import pytest
import torch

from conftest import ROOT, program_of
from kprlang.cli import main as kprc
from kprlang.formulas import FormulaFigures, LevelFigures, formula_diagnostics
from runtime.study.data import held_out_episodes
from runtime.study.formulas import _kept, _without

GOLDEN = ROOT / "tests" / "golden"


def test_every_fifth_episode_is_held_out_and_a_short_run_holds_out_its_last():
    assert held_out_episodes(1) == []
    assert held_out_episodes(2) == [1]
    assert held_out_episodes(5) == [4]
    assert held_out_episodes(12) == [4, 9]


# Two states, three formulas, two actions; the vote keeps k = 1 (the lowest entropy).
PROBS = torch.tensor([[[0.9, 0.1], [0.6, 0.4], [0.2, 0.8]],    # keeps r0 (entropy of 0.9 < of 0.8) -> action 0
                      [[0.5, 0.5], [0.3, 0.7], [0.95, 0.05]]])  # keeps r2 -> action 0
TARGETS = torch.tensor([1, 1])


def test_kept_is_the_votes_lowest_entropy_choice():
    assert _kept(PROBS, 1).tolist() == [[True, False, False], [False, False, True]]
    assert _kept(PROBS, 2).tolist() == [[True, False, True], [False, True, True]]


def test_leaving_a_formula_out_of_the_vote_by_hand():
    decided = torch.tensor([0, 0])  # the full vote: wrong on both states
    gains, ses = _without(PROBS, 1, TARGETS, decided)
    # without r0: state 0 keeps r2 (action 1, right), state 1 still r2 (wrong): +1/2, se of (1, 0) = 0.5
    # without r1: nothing changes; without r2: state 1 keeps r1 (r0's uniform output is less sure): +1/2
    assert gains == pytest.approx([0.5, 0.0, 0.5])
    assert ses == pytest.approx([0.5, 0.0, 0.5])


SOURCE = GOLDEN.joinpath("W301.kpr").read_text()


def _level(agreement=0.9, kept=0.5, without=-0.01, se=0.01) -> LevelFigures:
    r3 = FormulaFigures(name="r3", text="TM -> T2 | T3", train_agreement=1.0, agreement=agreement, kept=kept,
                        kept_attacked={"fgsm": kept}, flips={"fgsm": 0.1}, without={"fgsm": without},
                        without_se={"fgsm": se})
    return LevelFigures(method="kpr", level="high", seed=0, states=100, vote_train_agreement=1.0, vote_agreement=0.9,
                        vote_agreement_attacked={"fgsm": 0.8}, main_flips={"fgsm": 0.3}, formulas=(r3,))


@pytest.mark.parametrize(("figures", "codes"), [
    (_level(agreement=0.5), []), (_level(agreement=0.49), ["W301"]),
    (_level(kept=0.02), []), (_level(kept=0.019), ["W302"]),
    (_level(without=0.03, se=0.02), []),  # above 2 points but within two standard errors
    (_level(without=0.02, se=0.001), []),  # two points exactly: not above
    (_level(without=0.03, se=0.01), ["W303"]),
])
def test_the_thresholds_of_the_formula_codes(figures, codes):
    program = program_of(SOURCE, "f.kpr")
    found = formula_diagnostics([figures], program)
    assert [d.code for d in found] == codes
    assert all((d.span.line, d.span.col) == (11, 5) for d in found)


def test_a_formula_edited_since_the_run_is_named_not_reported(tmp_path, capsys):
    shutil.copytree(GOLDEN / "W301.run", tmp_path / "W301.run")
    (tmp_path / "W301.kpr").write_text(SOURCE.replace("TM -> T2 | T3", "TM -> T2"))
    with contextlib.chdir(tmp_path):
        assert kprc(["check", "--format", "json", "--run", "W301.run", "W301.kpr"]) == 0
    out, err = capsys.readouterr()
    assert [d["code"] for d in json.loads(out)] == []
    assert "W301.kpr: high.r3 changed since the run in W301.run: not reported" in err


def test_noqa_silences_a_run_code_and_is_not_unused_without_the_run(tmp_path, capsys):
    shutil.copytree(GOLDEN / "W302.run", tmp_path / "W302.run")
    (tmp_path / "W302.kpr").write_text(SOURCE.replace("r3: TM -> T2 | T3", "r3: TM -> T2 | T3  # noqa: W302"))
    with contextlib.chdir(tmp_path):
        for run in (["--run", "W302.run"], []):
            assert kprc(["check", "--format", "json", *run, "W302.kpr"]) == 0
            assert json.loads(capsys.readouterr().out) == []


def test_a_run_of_another_file_or_no_run_is_one_line_and_exit_2(tmp_path, capsys):
    with contextlib.chdir(GOLDEN):
        assert kprc(["check", "--run", "W301.run", "W302.kpr"]) == 2
        assert capsys.readouterr().err.strip().endswith("W301.kpr, not of W302.kpr")
        assert kprc(["check", "--run", str(tmp_path), "W302.kpr"]) == 2
        assert capsys.readouterr().err.strip() == (f"kprc check: --run {tmp_path}: {tmp_path}/results.json does not "
                                                   f"exist: is {tmp_path} the --out of a finished `kprc run`?")
        (tmp_path / "results.json").write_text('{"formulas": 3}')
        assert kprc(["check", "--run", str(tmp_path), "W302.kpr"]) == 2
        assert "is not a kprc run's results" in capsys.readouterr().err


def test_a_smoke_run_measures_every_kpr_network_and_reports_the_formulas(smoke_run, capsys):
    out = smoke_run("knowledge/goalgrid.kpr")
    capsys.readouterr()  # the run's own console lines, where this test made the session's run
    results = json.loads((out / "results.json").read_text())
    figures = [LevelFigures.model_validate(f) for f in results["formulas"]]
    assert {(f.method, f.level) for f in figures} >= {("kpr", "high"), ("kpr_no_state", "high")}
    for f in figures:
        assert 0 < f.states <= 512 and set(f.main_flips) == set(f.vote_agreement_attacked)
        for ff in f.formulas:
            assert 0.0 <= ff.agreement <= 1.0 and 0.0 <= ff.kept <= 1.0 and set(ff.flips) == set(f.main_flips)
    for name, info in results["training"].items():  # every fitted model: train and held-out agreement
        if name.startswith(("kpr", "mlp_fusion", "distillation")):
            assert 0.0 <= info["train_agreement"] <= 1.0 and 0.0 <= info["held_out_agreement"] <= 1.0, name
    assert "## Your formulas" in (out / "report.md").read_text()
    program = Path(results["source"]["program"])
    assert kprc(["check", "--format", "json", "--run", str(out), str(program)]) == 0
    found = json.loads(capsys.readouterr().out)
    assert {d["code"] for d in found} <= {"W301", "W302", "W303"}


def test_a_formula_flagged_in_several_levels_gets_one_diagnostic_naming_each():
    program = program_of(SOURCE + "rules low = high[r2, r3]\n", "f.kpr")
    low = _level(agreement=0.2).model_copy(update={"level": "low"})
    (d,) = formula_diagnostics([low, _level(agreement=0.4)], program)
    assert (d.code, d.span.line, d.span.col) == ("W301", 11, 5)
    assert d.message.endswith("few held-out states: 20% in low; 40% in high")
