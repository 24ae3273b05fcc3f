"""What the tables and the figures of a report name alike: each method's label, the attacks' names, the
methods in report order, the benign cells, whether scores are normalised, and every figure's caption."""

from __future__ import annotations

from kprlang import ir, registry
from runtime.report import stats
from runtime.results import WORST, Aggregate, Cell, Results, Row, Summary


def label(row: Row | Summary | Aggregate, results: Results) -> str:
    """The method's name in the report (`kprlang.registry.METHODS`)."""
    return registry.METHODS[row.method].label_for(row.level, results.ensemble_size)


def attack_name(attack: str) -> str:
    return "Worst case" if attack == WORST else registry.ATTACKS[attack].label


def columns(results: Results, attacks: tuple[str, ...]) -> tuple[str, ...]:
    """A table's attack columns: ``attacks``, then the worst case over them where the study has it."""
    return (*attacks, WORST) if any(r.attack == WORST for r in results.rows) else attacks


def method_labels(results: Results) -> list[str]:
    """Every method's label, in report order (the summary's)."""
    return list(dict.fromkeys(label(c, results) for c in results.summary))


def normalised(results: Results) -> bool:
    """Whether the normalised return is defined: the main policy is above the random policy benign in
    every seed."""
    return stats.score_name(results.rows) == "normalized_return"


def rows_by_cell(results: Results) -> dict[Cell, Row]:
    """Each cell's row, for a study of one seed and one draw a cell (else the last row of each)."""
    return {r.cell: r for r in results.rows}


def benign(results: Results) -> dict[str, Summary]:
    """Method label -> its benign summary."""
    return {label(c, results): c for c in results.summary if c.attack == "none"}


def figure_target(exp: ir.Experiment) -> str:
    """The target of figure 4 and the levels table: the paper's ``main`` where the experiment has it,
    else its first."""
    return "main" if "main" in exp.targets else exp.targets[0]


def caption(results: Results) -> str:
    """What every figure names: the env, the budget, the seeds and the episodes a cell."""
    seeds = ", ".join(map(str, results.seeds))
    return (f"{results.env}, budget {results.budget}, seed{'s' * (len(results.seeds) > 1)} {seeds}, "
            f"{results.episodes} episodes a cell")
