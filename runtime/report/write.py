"""results.json, results.csv, report.md, report.html (`runtime.report.html`) and figures/*.png
(`runtime.report.figures`) from a study's `Results`; every file is written atomically.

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
from runtime.report.figures import figure_names
from runtime.report.headline import caveats, headline
from runtime.report.html import render_html
from runtime.report.labels import (attack_name, benign, columns, figure_target, label, method_labels, normalised,
                                   rows_by_cell)
from runtime.report.stats import retention_interval
from runtime.results import Results, Row, Summary, describe_origin

COLUMNS = ("method", "level", "draw", "attack", "eps", "target", "episodes", "mean_return", "stderr", "success_rate",
           "normalized_return", "flip_rate", "top_action", "top_action_share", "seed", "budget")


def _csv(results: Results) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in results.rows:
        w.writerow({k: getattr(r, k) for k in COLUMNS})
    return buf.getvalue()


def _cell_text(results: Results) -> Callable[[Summary], str]:
    """One seed, one draw: mean return (standard error over episodes) · normalised return. Otherwise:
    the score's mean [95% interval over seeds], and a sampled level's range over its draws."""
    rows = rows_by_cell(results)

    def text(c: Summary) -> str:
        if c.seeds == 1 and c.draws == 1:
            r = rows[c.cell]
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
    for m in method_labels(results):
        if len(cols) > 1 and not any(m in col for col in cols[1:]):
            continue
        cells = [m]
        for col, top in zip(cols, best):
            c = col.get(m)
            cells.append("" if c is None else f"**{text(c)}**" if c.mean == top else text(c))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _table(results: Results, target: str | None, attack: str) -> str:
    """Methods x (benign, ``attack`` at each eps), with the success rate."""
    attacked = [c for c in results.summary if c.attack == attack and c.target == target]
    eps_values = sorted({c.eps for c in attacked})
    cols = [benign(results)] + [{label(c, results): c for c in attacked if c.eps == e} for e in eps_values]
    head = ["method", "benign"] + [f"{attack_name(attack)} eps={e:g}" for e in eps_values]
    text = _cell_text(results)
    return _grid(results, head, cols,
                 lambda c: text(c) if c.success_rate is None else f"{text(c)} · {100 * c.success_rate:.0f}%")


def _paper_table(results: Results, target: str, attacks: tuple[str, ...], eps: float) -> str:
    """The paper's table 1/2: methods x (benign, every attack at the study's eps)."""
    cols = [benign(results)] + [{label(c, results): c for c in results.summary if c.attack == a and c.target == target
                                  and c.eps == eps} for a in attacks]
    head = ["method", "benign"] + [attack_name(a) for a in attacks]
    return _grid(results, head, cols, _cell_text(results))


def failure_table(results: Results, mode: str, target: str, attacks: tuple[str, ...], eps: float) -> str:
    """Methods x (benign, every attack at ``eps`` with ``target``): the percentage of episodes in which
    failure ``mode`` happened, averaged over the rows of a cell (seeds, draws)."""
    conds = [("none", None)] + [(a, target) for a in attacks]
    head = ["method", "benign"] + [attack_name(a) for a in attacks]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in method_labels(results):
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
                  "mean (meaningful while returns stay positive, as Atari scores do), with one seed its 95% "
                  "bootstrap interval over episodes [low, high] (the benign and the attacked episodes resampled "
                  "independently). Every attack at the study's eps; best mean per game and column in bold.")


def table1(runs: list[Results], target: str = "main") -> str:
    """The paper's table 1 layout over one or more studies (one per game): a line per (method, game),
    benign then each attack at the study's eps, cells ``mean (stderr) · retention`` (`RETENTION_NOTE`)."""
    attacks = list(dict.fromkeys(a for r in runs for a in (c.attack for c in r.summary) if a != "none"))
    lines = ["| method | game | benign | " + " | ".join(attack_name(a) for a in attacks) + " |",
             "|" + "---|" * (3 + len(attacks))]
    for results in runs:
        study_eps = _study_eps(results)
        cells: dict[str, dict[str, list[Row]]] = {}
        for key in ["none", *attacks]:
            for m in method_labels(results):
                rows = [r for r in results.rows if label(r, results) == m and r.attack == key
                        and (key == "none" or (r.eps == study_eps and r.target == target))]
                if not rows and key != "none":  # a study without the main policy's self rows: its self is main
                    rows = [r for r in results.rows if label(r, results) == m and r.method == "main"
                            and r.attack == key and r.eps == study_eps and r.target == "main"]
                if rows:
                    cells.setdefault(m, {})[key] = rows
        best = {k: max((_mean_and_error(v[k])[0] for v in cells.values() if k in v), default=None)
                for k in ["none", *attacks]}
        for i, (m, by_attack) in enumerate(cells.items()):
            benign = by_attack.get("none", [])
            benign_return = _mean_and_error(benign)[0] if benign else float("nan")
            out = [m, results.env if i == 0 else ""]
            for k in ["none", *attacks]:
                if k not in by_attack:
                    out.append("")
                    continue
                mean, err = _mean_and_error(by_attack[k])
                text = f"{mean:.1f} ({err:.1f})"
                if k != "none":
                    text += f" · {100 * mean / benign_return:.0f}%" if benign_return > 0 else " · n/a"
                    text += _retention_interval(benign, by_attack[k]) if benign_return > 0 else ""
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


def _retention_interval(benign: list[Row], attacked: list[Row]) -> str:
    """`` [low, high]`` in percent: the retention's bootstrap interval over the episodes of one seed's cell
    (`runtime.report.stats.retention_interval`); empty over several rows (seeds, draws) or without the
    episodes' returns (a results.json written before they were kept)."""
    if len(benign) != 1 or len(attacked) != 1 or not benign[0].returns or not attacked[0].returns:
        return ""
    _, lo, hi = retention_interval(benign[0].returns, attacked[0].returns)
    return f" [{100 * lo:.0f}, {100 * hi:.0f}]"


def _mean_and_error(rows: list[Row]) -> tuple[float, float]:
    """Rows of one cell over seeds and draws -> (mean return, its standard error: over episodes with one
    seed and draw, else over the rows, seeds and draws alike)."""
    means = [r.mean_return for r in rows]
    if len(rows) == 1:
        return means[0], rows[0].stderr
    return float(np.mean(means)), float(np.std(means, ddof=1) / math.sqrt(len(means)))


def _protocol(results: Results) -> list[str]:
    """The report's lines on how the evaluation attacked (`Results.attack_protocol`)."""
    record = results.attack_protocol
    if not record:
        return []
    lines = [f"Attack protocol `{record['name']}` (version {record['version']}), every per-step attack against the "
             "victim's clean greedy action:"]
    for attack, a in record["attacks"].items():
        settings = ", ".join(f"{k} {v}" for k, v in a.items()
                             if k not in ("loss", "random_start", "step", "step_size_of_eps", "director"))
        step = f", step {a['step_size_of_eps']:g} eps" if a.get("step_size_of_eps") else ""
        start = ", from a random start" if a.get("random_start") else ""
        lines.append(f"- {attack_name(attack)}{': ' + settings if settings else ''}{step}{start}; objective: {a['loss']}"
                     + (f"; its director per victim: {_director(a['director'])}." if "director" in a else "."))
    return ["", *lines, ""]


def _director(d: dict) -> str:
    """A learned adversary's director training in words (`runtime.learn.attacker.director_record`)."""
    return (f"{d['learner'].upper()}, {d['attacker_steps']:,} attacker steps in {d['envs']} envs (rollouts of "
            f"{d['rollout_steps']}), {d['arch']} {tuple(d['hidden'])}, lr {d['lr']:g}")


def _software(results: Results) -> list[str]:
    """The report's line on the code a study ran: kprlang's commit and the versions it ran with."""
    commit = results.source.commit if results.source else None
    parts = ([f"kprlang at commit `{commit}`"] if commit else []) + [f"{k} {v}" for k, v in results.packages.items()]
    return [f"Software: {', '.join(parts)}."] if parts else []


def _markdown(results: Results, program: ir.Program) -> str:
    exp = program.experiment
    seeds = ", ".join(map(str, results.seeds))
    score = "normalised return" if normalised(results) else "mean return"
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
        *_software(results),
        *_protocol(results),
        *(["KPR without the state node is the ablation of KPR's state node that DESIGN.md asks for: it runs wherever `kpr` "
           "is listed."] if any(r.method == "kpr_no_state" for r in results.rows) else []),
        "",
        ("Normalised return: `(R - R_random) / (R_main_benign - R_random)`, per seed." if normalised(results) else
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
                  _paper_table(results, target, columns(results, exp.attacks), exp.eps)]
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
                      failure_table(results, mode, target, columns(results, exp.attacks), exp.eps)]
    parts += ["", "## Knowledge levels (figure 4 D/E)", "",
              f"KPR per level, benign and under each attack at eps = {exp.eps:g} with target = "
              f"{figure_target(exp)}.", "",
              _levels_table(results, program)]
    for target in exp.targets:
        for attack in columns(results, exp.attacks):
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
    parts += ["", "Figures: " + ", ".join(f"`figures/{p}`" for p in figure_names(program)), ""]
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


def write_report(results: Results, program: ir.Program, run_dir: Path, figures: dict[str, bytes]) -> None:
    """results.json, results.csv, the figures (from `runtime.report.figures.draw_figures`), report.md and report.html."""
    write_text_atomic(run_dir / "results.json", results.model_dump_json(indent=2) + "\n")
    write_text_atomic(run_dir / "results.csv", _csv(results))
    for name, data in figures.items():
        write_bytes_atomic(run_dir / "figures" / name, data)
    markdown = _markdown(results, program)
    write_text_atomic(run_dir / "report.md", markdown)
    write_text_atomic(run_dir / "report.html", render_html(markdown, results, figures))
