"""The paper's table 1 layout (`runtime.report.table1`, `kprc table`): raw returns with retention, per game."""

from __future__ import annotations

import json

from conftest import program_of
from kprlang.cli import main as kprc
from runtime.report.write import table1
from runtime.results import Results, Row
from runtime.report.stats import summarise


def _row(method: str, attack: str, mean: float, target: str | None = None, level: str | None = None) -> Row:
    return Row(method=method, level=level, attack=attack, eps=0.0 if attack == "none" else 0.01, target=target,
               episodes=2, mean_return=mean, stderr=1.5, success_rate=None, normalized_return=float("nan"),
               flip_rate=0.0, seed=0, budget="smoke")


def _results(env: str, rows: list[Row]) -> Results:
    summary, aggregates = summarise(rows, 0.01, ["fgsm"], ["main", "self"])
    return Results(program=f"{env}.kpr", env=env, budget="smoke", seed=0, seeds=(0,), device="cpu", episodes=2,
                   ensemble_size=5, random_return=0.0, rows=tuple(rows), summary=summary, aggregates=aggregates,
                   timings={}, training={}, machine={})


RIVER = _results("riverraid", [
    _row("main", "none", 800.0), _row("main", "fgsm", 200.0, "main"),
    _row("kpr", "none", 1000.0, level="paper"), _row("kpr", "fgsm", 750.0, "main", "paper"),
    _row("kpr", "fgsm", 100.0, "self", "paper"),
])
SPACE = _results("spaceinvaders", [_row("main", "none", 0.0), _row("main", "fgsm", 0.0, "main")])


def test_table1_gives_raw_returns_with_retention_per_game():
    text = table1([RIVER, SPACE], "main")
    lines = text.splitlines()
    assert lines[0] == "| method | game | benign | FGSM |"
    assert "| main policy | riverraid | 800.0 (1.5) | 200.0 (1.5) · 25% |" in lines
    assert "| KPR (paper) |  | **1000.0 (1.5)** | **750.0 (1.5) · 75%** |" in lines  # best per game, in bold
    assert "| main policy | spaceinvaders | **0.0 (1.5)** | **0.0 (1.5) · n/a** |" in lines  # no retention of 0


def test_table1_gives_one_seeds_retention_an_interval_over_its_episodes():
    """With each episode's return kept, a one-seed cell's retention gets its bootstrap interval
    (`runtime.report.stats.retention_interval`): constant returns give a point; spread returns an interval
    around the ratio of the means; no benign return to keep, none."""
    def kept(row: Row, returns: tuple[float, ...]) -> Row:
        return row.model_copy(update={"returns": returns, "mean_return": sum(returns) / len(returns)})
    rows = [kept(_row("main", "none", 0), (800.0, 800.0)), kept(_row("main", "fgsm", 0, "main"), (200.0, 200.0)),
            kept(_row("kpr", "none", 0, level="paper"), (500.0, 1000.0, 1500.0)),
            kept(_row("kpr", "fgsm", 0, "main", "paper"), (0.0, 500.0, 1000.0))]
    lines = table1([_results("riverraid", rows)], "main").splitlines()
    assert "| main policy | riverraid | 800.0 (1.5) | 200.0 (1.5) · 25% [25, 25] |" in lines
    kpr = next(line for line in lines if line.startswith("| KPR (paper)"))
    low, high = (int(v) for v in kpr.split("· 50% [")[1].split("]")[0].split(", "))
    assert 0 <= low < 50 < high <= 200
    assert "· n/a** |" in table1([_results("spaceinvaders", [kept(_row("main", "none", 0), (0.0, 0.0)),
                                                            kept(_row("main", "fgsm", 0, "main"), (0.0, 0.0))])],
                               "main")


def test_table1_target_self_reads_the_main_policys_own_attack():
    lines = table1([RIVER], "self").splitlines()
    assert "| main policy | riverraid | 800.0 (1.5) | **200.0 (1.5) · 25%** |" in lines
    assert "| KPR (paper) |  | **1000.0 (1.5)** | 100.0 (1.5) · 10% |" in lines


def test_kprc_table_reads_run_directories(tmp_path, capsys):
    for r in (RIVER, SPACE):
        (tmp_path / r.env).mkdir()
        (tmp_path / r.env / "results.json").write_text(r.model_dump_json())
    assert json.loads((tmp_path / "spaceinvaders" / "results.json").read_text())["rows"][0]["normalized_return"] is None
    out = tmp_path / "table1.md"
    assert kprc(["table", str(tmp_path / "riverraid"), str(tmp_path / "spaceinvaders"), "--out", str(out)]) == 0
    text = out.read_text()
    assert "## target = main" in text and "## target = self" in text and "spaceinvaders smoke" in text
    assert kprc(["table", str(tmp_path / "nowhere")]) == 2
    assert "nowhere/results.json: cannot read it" in capsys.readouterr().err


def test_report_of_an_experiment_without_target_main_uses_its_own_target(tmp_path):
    """Figure 4 and the levels table read `target = main` where the experiment has it, else its first
    target (a study of `targets = [self]` alone once ended in a StopIteration from the figures)."""
    from runtime.report.figures import draw_figures
    from runtime.report.write import write_report

    program = program_of(
        'env goalgrid\nmain TM "m" { reward = 10 * reach(color=orange) - 1 }\n'
        'task T1 "a" { reward = 10 * reach(shape=star) - 1 }\nrules high { r1: TM -> T1 }\n'
        "experiment { attacks = [fgsm]\n eps = 0.01\n targets = [self] }\n", str(tmp_path / "self.kpr"))
    rows = [_row("main", "none", 8.0), _row("main", "fgsm", 2.0, "self"),
            _row("kpr", "none", 7.0, level="high"), _row("kpr", "fgsm", 5.0, "self", "high")]
    summary, aggregates = summarise(rows, 0.01, ["fgsm"], ["self"])
    results = Results(program=str(program.path), env="goalgrid", budget="smoke", seed=0, seeds=(0,), device="cpu",
                      episodes=2, ensemble_size=5, random_return=0.0, rows=tuple(rows), summary=summary,
                      aggregates=aggregates, timings={}, training={}, machine={})
    write_report(results, program, tmp_path, draw_figures(results, program, {}))
    report = (tmp_path / "report.md").read_text()
    assert "with target = self." in report
    assert (tmp_path / "figures" / "fig4_de.png").stat().st_size > 0


def test_learning_curves_are_a_grid_not_a_strip(tmp_path):
    """19 tasks' curves (the food court's count) in rows of `CURVE_COLUMNS`, not one 8,316-pixel row; the
    NaN rows of a curve (no episode finished) are left out instead of breaking the line."""
    import struct

    from runtime.exec.logs import MetricRows
    from runtime.report.figures import CURVE_COLUMNS, learning_curves_figure

    curves = {}
    for i in range(19):
        rows = MetricRows()
        for step in range(1, 6):
            rows(step * 100, {"charts/episodic_return": float("nan") if step == 3 else float(step + i)})
        rows.write(tmp_path / f"T{i}.csv")
        curves[f"T{i}"] = tmp_path / f"T{i}.csv"
    png = learning_curves_figure(curves, 1, "goalgrid, budget cpu, seed 0")
    width, height = struct.unpack(">II", png[16:24])  # the IHDR chunk
    rows_of_panels = -(-19 // CURVE_COLUMNS)
    assert width < 2000 and height > 300 * rows_of_panels


def test_table1_gives_the_main_policy_one_standard_error_whatever_the_target():
    """The main policy's target = self cell is its target = main one: the same (stderr), not the 0.0 spread of
    the two identical rows taken together."""
    from runtime.report.write import _episodes_without_success, table1

    results = _results("riverraid", [_row("main", "none", 800.0), _row("main", "fgsm", 200.0, "main"),
                                     _row("main", "fgsm", 200.0, "self")])
    for target in ("main", "self"):
        assert "200.0 (1.5) · 25%" in table1([results], target)
    assert _episodes_without_success(results)
    gridworld = _results("goalgrid", [r.model_copy(update={"success_rate": 0.5}) for r in results.rows])
    assert not _episodes_without_success(gridworld)  # its report reads success rates, not retention
