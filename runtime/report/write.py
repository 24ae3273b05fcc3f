"""results.json, results.csv, report.md, report.html (`runtime.report.html`) and figures/*.png from a
study's `Results`.

Every file is written atomically; the figures are matplotlib (Agg) PNGs:

* ``fig4_bc.png``: each method's return, benign (figure 4 B) and under the study's first attack at its
  eps with ``target = main`` (figure 4 C; an experiment without that target: its first one);
* ``fig4_de.png``: KPR's return per knowledge level, benign and attacked so (figure 4 D/E);
* ``return_vs_eps_<attack>_<target>.png``: normalised return of every method against eps (the raw
  return where normalisation is undefined);
* ``flip_rate_<target>.png``: the fraction of decisions each attack changed, per method, at the study's eps;
* ``learning_curve_<policy>.png``: each trained policy's episodic return and loss (DQN's TD loss, PPO's
  value loss) against env steps (Atari: emulator frames); ``learning_curves.png``: every policy's
  return, one panel per task.

`table1` renders the paper's table 1 layout (raw returns with retention) for one study or, through
``kprc table RUN_DIR...``, for several (one per game).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Callable

import numpy as np

from kprlang import ir, registry
from kprlang.diagnostics import render_text
from kprlang.files import write_bytes_atomic, write_text_atomic
from kprlang.formulas import formula_diagnostics, formulas_table
from runtime.report.headline import caveats, headline
from runtime.report.html import render_html
from runtime.exec.logs import read_metrics
from runtime.report import stats
from runtime.results import Aggregate, Results, Row, Summary, describe_origin

COLUMNS = ("method", "level", "draw", "attack", "eps", "target", "episodes", "mean_return", "stderr", "success_rate",
           "normalized_return", "flip_rate", "seed", "budget")


def label(row: Row | Summary | Aggregate, results: Results) -> str:
    """The method's name in the report (`kprlang.registry.METHODS`)."""
    return registry.METHODS[row.method].label_for(row.level, results.ensemble_size)


def attack_name(attack: str) -> str:
    return registry.ATTACKS[attack].label


def _csv(results: Results) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in results.rows:
        w.writerow({k: getattr(r, k) for k in COLUMNS})
    return buf.getvalue()


def _methods(results: Results) -> list[str]:
    return list(dict.fromkeys(label(c, results) for c in results.summary))


def _normalised(results: Results) -> bool:
    """Whether the normalised return is defined: the main policy is above the random policy benign in
    every seed."""
    return stats.score_name(results.rows) == "normalized_return"


def _one_row(results: Results) -> dict[tuple, Row]:
    return {(r.method, r.level, r.attack, r.eps, r.target): r for r in results.rows}


def _cell_text(results: Results) -> Callable[[Summary], str]:
    """One seed, one draw: mean return (standard error over episodes) · normalised return. Otherwise:
    the score's mean [95% interval over seeds], and a sampled level's range over its draws."""
    rows = _one_row(results)

    def text(c: Summary) -> str:
        if c.seeds == 1 and c.draws == 1:
            r = rows[(c.method, c.level, c.attack, c.eps, c.target)]
            raw = f"{r.mean_return:.2f} ({r.stderr:.2f})"
            return raw if math.isnan(r.normalized_return) else f"{raw} · {r.normalized_return:.2f}"
        if c.seeds > 1:
            out = f"{c.mean:.2f} [{c.ci_low:.2f}, {c.ci_high:.2f}]"
        else:  # one seed, several draws: as the other rows, the mean return, then the normalised one
            out = f"{c.mean_return:.2f}" + (f" · {c.mean:.2f}" if c.score == "normalized_return" else "")
        if c.draw_means:
            out += f" (draws {min(c.draw_means):.2f} to {max(c.draw_means):.2f})"
        return out
    return text


def _grid(results: Results, head: list[str], cols: list[dict[str, Summary]], text: Callable[[Summary], str]) -> str:
    """A markdown table: one line per method that has a cell past the first column, one column per
    ``cols`` entry (method label -> cell), ``text(cell)`` in each, the best mean of each column in bold."""
    best = [max(c.mean for c in col.values()) if col else None for col in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in _methods(results):
        if len(cols) > 1 and not any(m in col for col in cols[1:]):
            continue
        cells = [m]
        for col, top in zip(cols, best):
            c = col.get(m)
            cells.append("" if c is None else f"**{text(c)}**" if c.mean == top else text(c))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _benign(results: Results) -> dict[str, Summary]:
    return {label(c, results): c for c in results.summary if c.attack == "none"}


def _table(results: Results, target: str | None, attack: str) -> str:
    """Methods x (benign, ``attack`` at each eps), with the success rate."""
    attacked = [c for c in results.summary if c.attack == attack and c.target == target]
    eps_values = sorted({c.eps for c in attacked})
    cols = [_benign(results)] + [{label(c, results): c for c in attacked if c.eps == e} for e in eps_values]
    head = ["method", "benign"] + [f"{attack_name(attack)} eps={e:g}" for e in eps_values]
    text = _cell_text(results)
    return _grid(results, head, cols,
                 lambda c: text(c) if c.success_rate is None else f"{text(c)} · {100 * c.success_rate:.0f}%")


def _paper_table(results: Results, target: str, attacks: tuple[str, ...], eps: float) -> str:
    """The paper's table 1/2: methods x (benign, every attack at the study's eps)."""
    cols = [_benign(results)] + [{label(c, results): c for c in results.summary if c.attack == a and c.target == target
                                  and c.eps == eps} for a in attacks]
    head = ["method", "benign"] + [attack_name(a) for a in attacks]
    return _grid(results, head, cols, _cell_text(results))


def failure_table(results: Results, mode: str, target: str, attacks: tuple[str, ...], eps: float) -> str:
    """Methods x (benign, every attack at ``eps`` with ``target``): the percentage of episodes in which
    failure ``mode`` happened, averaged over the rows of a cell (seeds, draws)."""
    conds = [("none", None)] + [(a, target) for a in attacks]
    head = ["method", "benign"] + [attack_name(a) for a in attacks]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in _methods(results):
        cells = []
        for attack, tgt in conds:
            rates = [r.failure_rates[mode] for r in results.rows if label(r, results) == m and r.attack == attack
                     and r.target == tgt and (attack == "none" or r.eps == eps) and mode in r.failure_rates]
            cells.append(f"{100 * float(np.mean(rates)):.0f}%" if rates else "")
        if any(cells):
            lines.append("| " + " | ".join([m, *cells]) + " |")
    return "\n".join(lines)


def _aggregate_table(results: Results, target: str) -> str:
    aggs = [a for a in results.aggregates if a.target == target]
    lines = ["| method | IQM over the attacks | 95% interval |", "|---|---|---|"]
    for a in sorted(aggs, key=lambda a: -a.iqm):
        interval = f"[{a.ci_low:.3f}, {a.ci_high:.3f}]" if len(results.seeds) > 1 else "(one seed)"
        lines.append(f"| {label(a, results)} | {a.iqm:.3f} | {interval} |")
    return "\n".join(lines)


def figure_target(exp: ir.Experiment) -> str:
    """The target of figure 4 and the levels table: the paper's ``main`` where the experiment has it,
    else its first."""
    return "main" if "main" in exp.targets else exp.targets[0]


def _levels_table(results: Results, program: ir.Program) -> str:
    """KPR per knowledge level: its draws, benign and each attack at the study's eps (`figure_target`)."""
    exp = program.experiment
    text = _cell_text(results)
    conds = [("none", None)] + [(a, figure_target(exp)) for a in exp.attacks]
    head = ["level", "draws", "formulas / tasks per draw"] + [
        "benign" if a == "none" else attack_name(a) for a, _ in conds]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in exp.levels:
        rs = program.rule_sets[name]
        drawn = rs.drawn()
        cells = {(c.attack, c.target): c for c in results.summary if c.method == "kpr" and c.level == name
                 and (c.attack == "none" or c.eps == exp.eps)}
        if not cells:
            continue
        size = f"{len(drawn[0].formulas)} / {len(drawn[0].tasks)}"
        lines.append("| " + " | ".join([name, str(len(drawn)), size] + [
            text(cells[k]) if k in cells else "" for k in conds]) + " |")
    return "\n".join(lines)


RETENTION_NOTE = ("Each cell: the mean return over seeds and episodes (its standard error over episodes with one "
                  "seed, over seeds with several) · retention, the attacked mean over the same method's benign "
                  "mean (meaningful while returns stay positive, as Atari scores do). Every attack at the study's "
                  "eps; best mean per game and column in bold.")


def table1(runs: list[Results], target: str = "main") -> str:
    """The paper's table 1 layout over one or more studies (one per game): a line per (method, game),
    benign then each attack at the study's eps, cells ``mean (stderr) · retention`` (`RETENTION_NOTE`)."""
    attacks = list(dict.fromkeys(a for r in runs for a in (c.attack for c in r.summary) if a != "none"))
    lines = ["| method | game | benign | " + " | ".join(attack_name(a) for a in attacks) + " |",
             "|" + "---|" * (3 + len(attacks))]
    for results in runs:
        study_eps = _study_eps(results)
        cells: dict[str, dict[str, tuple[float, float]]] = {}
        for key in ["none", *attacks]:
            for m in _methods(results):
                rows = [r for r in results.rows if label(r, results) == m and r.attack == key
                        and (key == "none" or (r.eps == study_eps and r.target == target))]
                if not rows and key != "none":  # a study without the main policy's self rows: its self is main
                    rows = [r for r in results.rows if label(r, results) == m and r.method == "main"
                            and r.attack == key and r.eps == study_eps and r.target == "main"]
                if rows:
                    cells.setdefault(m, {})[key] = _mean_and_error(rows)
        best = {k: max((v[k][0] for v in cells.values() if k in v), default=None) for k in ["none", *attacks]}
        for i, (m, by_attack) in enumerate(cells.items()):
            benign = by_attack.get("none", (float("nan"), 0.0))[0]
            out = [m, results.env if i == 0 else ""]
            for k in ["none", *attacks]:
                if k not in by_attack:
                    out.append("")
                    continue
                mean, err = by_attack[k]
                text = f"{mean:.1f} ({err:.1f})"
                if k != "none":
                    text += f" · {100 * mean / benign:.0f}%" if benign > 0 else " · n/a"
                out.append(f"**{text}**" if mean == best[k] else text)
            lines.append("| " + " | ".join(out) + " |")
    return "\n".join(lines)


def _episodes_without_success(results: Results) -> bool:
    """Whether the env's episodes have no success to count (Atari's): where table 1's raw returns with
    retention are the result; an env with a target (the gridworld, the food court) is read by its rates."""
    return bool(results.rows) and all(r.success_rate is None for r in results.rows)


def _study_eps(results: Results) -> float:
    """The eps the study was run at: the one most cells were evaluated at (the sweep adds the others)."""
    counts: dict[float, int] = {}
    for r in results.rows:
        if r.attack != "none":
            counts[r.eps] = counts.get(r.eps, 0) + 1
    return max(counts, key=lambda e: (counts[e], -e))


def _mean_and_error(rows: list[Row]) -> tuple[float, float]:
    """Rows of one cell over seeds and draws -> (mean return, its standard error: over episodes with one
    seed and draw, else over the rows, seeds and draws alike)."""
    means = [r.mean_return for r in rows]
    if len(rows) == 1:
        return means[0], rows[0].stderr
    return float(np.mean(means)), float(np.std(means, ddof=1) / math.sqrt(len(means)))


def _markdown(results: Results, program: ir.Program) -> str:
    exp = program.experiment
    seeds = ", ".join(map(str, results.seeds))
    score = "normalised return" if _normalised(results) else "mean return"
    parts = [
        f"# KPR study: {Path(results.program).name}",
        "",
        *_answer(results, exp),
        "",
        "## Settings",
        "",
        f"Environment `{results.env}`, budget `{results.budget}`, seed{'s' * (len(results.seeds) > 1)} {seeds}, "
        f"device `{results.device}`, {results.episodes} evaluation episodes per cell (the same seeded episodes "
        f"for every method); fusion data `{results.fusion_data}` ({registry.FUSION_DATA[results.fusion_data]}).",
        f"Random policy: mean return {results.random_return:.2f}.",
        *(f"Main policy: {note}." for note in results.main_policy),
        *([("Recycled policies: " + "; ".join(f"{task}: {describe_origin(o)}" for task, o in results.recycled.items())
            + ".")] if results.recycled else []),
        "Machine: " + ", ".join(f"{k} {v}" for k, v in results.machine.items()) + ".",
        *(["KPR without the state node is the ablation of KPR's state node that DESIGN.md asks for: it runs wherever `kpr` "
           "is listed."] if any(r.method == "kpr_no_state" for r in results.rows) else []),
        "",
        ("Normalised return: `(R - R_random) / (R_main_benign - R_random)`, per seed." if _normalised(results) else
         "Normalised return: undefined here (the main policy is not above the random policy benign), so the"
         " tables and figures give raw returns.") + " Best mean per column in bold.",
        "Each cell: " + (f"the {score}'s mean over the {len(results.seeds)} seeds [95% percentile bootstrap interval"
                         " over seeds]" if len(results.seeds) > 1 else
                         "mean return (standard error over episodes) · normalised return") +
        "; a sampled level's cell is the mean over its draws (in each seed), with the range of the draws' means." +
        (" The per-attack tables add the success rate." if results.summary and results.summary[0].success_rate is not None
         else ""),
    ]
    for target in exp.targets:
        what = registry.TARGETS[target]
        parts += ["", f"## Table: every attack at eps = {exp.eps:g}, target = {target}", "",
                  f"Over {results.episodes} episodes per cell; {what}.", "",
                  _paper_table(results, target, exp.attacks, exp.eps)]
    if _episodes_without_success(results):  # the paper's table 1 layout: Atari's scores, not a rate of success
        for target in exp.targets:
            parts += ["", f"## Raw returns with retention, target = {target}", "", RETENTION_NOTE, "",
                      table1([results], target)]
    for target in exp.targets:
        parts += ["", f"## Aggregate: interquartile mean over the attacks at eps = {exp.eps:g}, target = {target}", "",
                  f"The IQM of the {score} over every (seed, attack), with a stratified bootstrap 95% interval "
                  "(attacks as strata, seeds resampled; rliable's method).", "",
                  _aggregate_table(results, target)]
    modes = sorted({mode for r in results.rows for mode in r.failure_rates})
    for mode in modes:
        for target in exp.targets:
            parts += ["", f"## Failure: {mode}, target = {target}", "",
                      f"Episodes in which it happened: {program.env.vocabulary.failure_mode(mode)}.", "",
                      failure_table(results, mode, target, exp.attacks, exp.eps)]
    parts += ["", "## Knowledge levels (figure 4 D/E)", "",
              f"KPR per level, benign and under each attack at eps = {exp.eps:g} with target = "
              f"{figure_target(exp)}.", "",
              _levels_table(results, program)]
    for target in exp.targets:
        for attack in exp.attacks:
            parts += ["", f"## {attack_name(attack)}, target = {target}", "", f"Target {target}: {registry.TARGETS[target]}.", "",
                      _table(results, target, attack)]
    if results.formulas:
        parts += ["", "## Your formulas", "", _formulas_note(results, program.experiment.eps), "", formulas_table(results.formulas)]
        diagnostics = formula_diagnostics(results.formulas, program)
        if diagnostics:
            source = _source_of(program)
            parts += ["", "What `kprc check --run` reports on them (`kprc explain CODE` says more):", "", "```",
                      *(render_text(d, source) for d in diagnostics), "```"]
        else:
            parts += ["", "No formula was flagged (W301-W303)."]
    parts += ["", "## Training", "", "Agreement: the fraction of states where a fitted model decides as the main "
              "policy, on the states it was fitted on (train) and on the fusion data's held-out episodes; a fusion "
              "model's `accuracy` and `loss` are on its training states (per state and formula for KPR).", "",
              "| artifact | figures |", "|---|---|"]
    for name, info in results.training.items():
        parts.append(f"| {name} | " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                                                for k, v in info.items() if not isinstance(v, (dict, list))) + " |")
    parts += ["", "## Wall time of this invocation", "",
              "`report` is drawing the figures; writing the files after it takes a fraction of a second.", "",
              "| stage | seconds |", "|---|---|"]
    parts += [f"| {k} | {v:.1f} |" for k, v in results.timings.items()]
    parts += ["", "Figures: " + ", ".join(f"`figures/{p}`" for p in _figure_names(results, program)), ""]
    return "\n".join(parts)


def _answer(results: Results, exp: ir.Experiment) -> list[str]:
    """The first section: `runtime.report.headline`'s lines and caveats, as the console prints them."""
    first, *per_target = headline(results, exp.targets, exp.attacks, exp.eps, exp.levels[-1] if exp.levels else None)
    out = ["## " + first.split("? ")[0] + "?", "", first.split("? ", 1)[1], ""]
    out += [f"- {line.strip()}" for line in per_target]
    notes = caveats(results, exp.attacks)
    if notes:
        out += ["", "Caveats:", "", *(f"- {c}" for c in notes)]
    return out


def _formulas_note(results: Results, eps: float) -> str:
    states = sorted({f.states for f in results.formulas})
    return (f"Each fitted KPR network on {'/'.join(map(str, states))} states of the fusion data's held-out episodes "
            "(never fitted on), averaged over seeds and a sampled level's draws: how often each formula's policy takes "
            "the main policy's action (agreement), how often the vote keeps it, and under each attack (against the "
            f"main policy, eps {eps:g}) how often it is kept, how often its action "
            "flips, and how many points of the vote's agreement leaving it out of the vote adds (negative: it helps). "
            "State-level figures (`kprlang.formulas`): no episode is played per formula.")


def _source_of(program: ir.Program) -> str | None:
    try:
        return Path(program.path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError, TypeError):
        return None


def _figure_names(results: Results, program: ir.Program) -> list[str]:
    exp = program.experiment
    names = ["fig4_bc.png", "fig4_de.png"]
    names += [f"return_vs_eps_{a}_{t}.png" for a in exp.attacks for t in exp.targets]
    names += [f"flip_rate_{t}.png" for t in exp.targets]
    return names + ["learning_curve_<policy>.png", "learning_curves.png"]


def _learning_curve(name: str, curve: Path, frame_skip: int = 1) -> bytes:
    """Episodic return and the loss against training steps (emulator frames where ``frame_skip`` > 1)."""
    import matplotlib.pyplot as plt

    metrics = read_metrics(curve)
    steps = [frame_skip * x for x in metrics.get("global_step", [])]
    loss = next((k for k in ("losses/td_loss", "losses/value_loss") if k in metrics), None)  # DQN's, PPO's
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, key in zip(axes, ("charts/episodic_return", loss)):
        if key is not None and key in metrics:  # rows without a finished episode (NaN) are left out, not gaps
            pts = [(x, y) for x, y in zip(steps, metrics[key]) if not math.isnan(y)]
            ax.plot([x for x, _ in pts], [y for _, y in pts], marker="." if len(pts) < 3 else None, label=key)
        ax.set_xlabel("emulator frames (all envs)" if frame_skip > 1 else "agent steps (all envs)")
        ax.set_ylabel(key or "no loss logged")
    fig.suptitle(f"{name}: training curve (CleanRL's metric names)")
    return _png(fig)


CURVE_COLUMNS = 4
"""Panels per row of ``learning_curves.png`` (19 panels in one row made an 8,316-pixel-wide strip)."""


def _learning_curves(curves: dict[str, Path], frame_skip: int = 1, title: str = "") -> bytes:
    """Every trained policy's episodic return against training frames (agent steps when ``frame_skip`` is
    1), one panel per task: the main task's seeds and its adversarial copy share a panel."""
    import matplotlib.pyplot as plt

    panels: dict[str, list[str]] = {}
    for name in sorted(curves):
        panels.setdefault(name.split("-")[0], []).append(name)
    cols = min(CURVE_COLUMNS, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, grid = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    axes = [ax for row in grid for ax in row]
    for ax in axes[len(panels):]:
        ax.axis("off")
    for i, (ax, (task, names)) in enumerate(zip(axes, panels.items())):
        for name in names:
            metrics = read_metrics(curves[name])
            if "charts/episodic_return" not in metrics:
                continue
            pts = [(frame_skip * x, y) for x, y in zip(metrics["global_step"], metrics["charts/episodic_return"])
                   if not math.isnan(y)]
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=name, lw=1)
        ax.set_title(task)
        ax.set_xlabel("emulator frames" if frame_skip > 1 else "agent steps")
        if i % cols == 0:
            ax.set_ylabel("charts/episodic_return")
        ax.legend(fontsize=6)
    fig.suptitle(f"{title}: every trained policy's training return")
    return _png(fig)


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
LINES = ("-", "--", "-.", ":")


def _caption(results: Results) -> str:
    """What every figure names: the env, the budget, the seeds and the episodes a cell."""
    seeds = ", ".join(map(str, results.seeds))
    return (f"{results.env}, budget {results.budget}, seed{'s' * (len(results.seeds) > 1)} {seeds}, "
            f"{results.episodes} episodes a cell")


def method_colours(results: Results) -> dict[str, str]:
    """One colour per method label, the same in every figure (matplotlib's tab10, then tab20)."""
    import matplotlib

    names = _methods(results)
    cmap = matplotlib.colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {m: matplotlib.colors.to_hex(cmap(i % cmap.N)) for i, m in enumerate(names)}


def _figures(results: Results, program: ir.Program) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exp = program.experiment
    attack, target = exp.attacks[0], figure_target(exp)
    summary = results.summary
    rows = _one_row(results)
    seeds = len(results.seeds) > 1
    normalised = _normalised(results)
    ylabel = "normalised return" if normalised else "episode return"
    colours = method_colours(results)
    errors = ("error bars: 95% bootstrap interval over seeds" if seeds else
              "error bars: standard error over episodes (a sampled level: the range of its draws)")
    caption = _caption(results)
    main = rows.get(("main", None, "none", 0.0, None))
    scale = 1.0 / (main.mean_return - results.random_return) if normalised and main is not None else 1.0

    def bar(c: Summary) -> tuple[float, tuple[float, float]]:
        """The plotted score and its error bar: the interval over seeds (several seeds), the range over a
        sampled level's draws (one seed), or the standard error over episodes (one seed, one draw)."""
        if seeds:
            return c.mean, (c.mean - c.ci_low, c.ci_high - c.mean)
        if c.draw_means:
            return c.mean, (c.mean - min(c.draw_means), max(c.draw_means) - c.mean)
        r = rows[(c.method, c.level, c.attack, c.eps, c.target)]
        return c.mean, (r.stderr * scale, r.stderr * scale)

    floor = 0.0 if normalised else results.random_return
    """Bars grow from the random policy's return (0 when normalised): a longer bar is a better result."""

    def baseline(ax) -> None:
        ax.axhline(floor, color="grey", ls=":", lw=1, label=f"random policy ({floor:.3g})")

    def bars(ax, cells: list[Summary], names: list[str], colour: list[str] | None = None) -> None:
        vals = [bar(c) for c in cells]
        ax.bar(range(len(cells)), [v - floor for v, _ in vals], bottom=floor,
               yerr=[[e[0] for _, e in vals], [e[1] for _, e in vals]], capsize=3, color=colour)
        ax.set_xticks(range(len(cells)), names, rotation=35, ha="right", fontsize=8)

    benign = _benign(results)
    hit = {label(c, results): c for c in summary if c.attack == attack and c.target == target and c.eps == exp.eps}
    out: dict[str, bytes] = {}

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, data, title in ((axes[0], benign, "B. benign"), (axes[1], hit, f"C. {attack_name(attack)} eps={exp.eps:g}, target = {target}")):
        bars(ax, list(data.values()), list(data), [colours[m] for m in data])
        ax.set_title(title)
        baseline(ax)
    axes[0].set_ylabel(ylabel)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{caption}; {errors}", fontsize=9)
    out["fig4_bc.png"] = _png(fig)

    levels = [name for name in exp.levels if any(c.method == "kpr" and c.level == name for c in summary)]
    fig, axes = plt.subplots(1, 2, figsize=(9, 4), sharey=True)
    for ax, cond, title in ((axes[0], "none", "D. benign"), (axes[1], attack, f"E. {attack_name(attack)} eps={exp.eps:g}")):
        cells = [next(c for c in summary if c.method == "kpr" and c.level == name and c.attack == cond
                      and (cond == "none" or (c.target == target and c.eps == exp.eps))) for name in levels]
        bars(ax, cells, levels)
        for i, c in enumerate(cells):  # each draw of a sampled level (its mean over seeds)
            if c.draw_means:
                ax.scatter([i] * len(c.draw_means), c.draw_means, color="black", s=12, zorder=3)
        ax.set_title(title + ("" if cond == "none" else f", target = {target}"))
        ax.set_xlabel("knowledge level")
        baseline(ax)
    axes[0].set_ylabel("KPR " + ylabel + " (dots: draws)")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{caption}; {errors}", fontsize=9)
    out["fig4_de.png"] = _png(fig)

    for a in exp.attacks:
        for t in exp.targets:
            fig, ax = plt.subplots(figsize=(7.5, 4.4))
            for k, m in enumerate(_methods(results)):
                pts = sorted((c.eps, c.mean) for c in summary if label(c, results) == m and c.attack == a
                             and c.target == t)
                if not pts:
                    continue
                pts = [(0.0, benign[m].mean)] + pts  # lines that coincide stay apart by their markers and dashes
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=MARKERS[k % len(MARKERS)],
                        ls=LINES[k % len(LINES)], color=colours[m], label=m, alpha=0.85)
            ax.set_xlabel("eps (L-inf)")
            ax.set_ylabel(ylabel + (" (mean over seeds)" if seeds else ""))
            ax.set_title(f"{attack_name(a)}, target = {t}; {caption}", fontsize=9)
            baseline(ax)
            ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
            out[f"return_vs_eps_{a}_{t}.png"] = _png(fig)

    for t in exp.targets:
        fig, ax = plt.subplots(figsize=(7, 4))
        names = [m for m in _methods(results)
                 if any(label(c, results) == m and c.target == t for c in summary)]
        width = 0.8 / max(1, len(exp.attacks))
        for i, a in enumerate(exp.attacks):
            vals = [np.mean([r.flip_rate for r in results.rows if label(r, results) == m and r.attack == a
                             and r.target == t and r.eps == exp.eps] or [0.0]) for m in names]
            ax.bar([j + i * width for j in range(len(names))], vals, width, label=attack_name(a))
        ax.set_xticks([j + 0.4 - width / 2 for j in range(len(names))], names, rotation=35, ha="right", fontsize=8)
        ax.set_ylabel(f"decisions changed at eps={exp.eps:g}")
        ax.set_title(f"target = {t}; {caption}", fontsize=9)
        ax.set_ylim(0, 1)  # a rate: the legend sits outside, not above 1
        ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
        out[f"flip_rate_{t}.png"] = _png(fig)
    return out


def draw_figures(results: Results, program: ir.Program, curves: dict[str, Path]) -> dict[str, bytes]:
    """Every figure of the module docstring as PNG bytes by file name; ``curves``: each trained
    policy's metrics CSV. The bulk of the report stage's time (matplotlib)."""
    figures = _figures(results, program)
    frame_skip = int(program.env.params.get("frame_skip", 1))
    for name, curve in curves.items():
        figures[f"learning_curve_{name}.png"] = _learning_curve(name, curve, frame_skip)
    if curves:
        figures["learning_curves.png"] = _learning_curves(curves, frame_skip, _caption(results))
    return figures


def write_report(results: Results, program: ir.Program, run_dir: Path, figures: dict[str, bytes]) -> None:
    """results.json, results.csv, the figures (from `draw_figures`), report.md and report.html."""
    write_text_atomic(run_dir / "results.json", results.model_dump_json(indent=2) + "\n")
    write_text_atomic(run_dir / "results.csv", _csv(results))
    for name, data in figures.items():
        write_bytes_atomic(run_dir / "figures" / name, data)
    markdown = _markdown(results, program)
    write_text_atomic(run_dir / "report.md", markdown)
    write_text_atomic(run_dir / "report.html", render_html(markdown, results, figures))
