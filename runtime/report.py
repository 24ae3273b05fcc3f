"""results.json, results.csv, report.md and figures/*.png from a study's `Results`.

Every file is written atomically; the figures are matplotlib (Agg) PNGs:

* ``fig4_bc.png``: each method's return, benign (figure 4 B) and under the study's attack at its eps
  with ``target = main`` (figure 4 C);
* ``fig4_de.png``: KPR's return per knowledge level, benign and attacked (figure 4 D/E);
* ``return_vs_eps_<attack>_<target>.png``: normalised return of every method against eps (the raw
  return where normalisation is undefined);
* ``flip_rate_<target>.png``: the fraction of decisions each attack changed, per method, at the study's eps;
* ``learning_curve_<policy>.png``: each trained policy's episodic return and TD loss against env steps.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Callable

from kprlang import ir, registry
from kprlang.files import write_bytes_atomic, write_text_atomic
from runtime.logs import read_metrics
from runtime.results import Results, Row

COLUMNS = ("method", "level", "attack", "eps", "target", "episodes", "mean_return", "stderr", "success_rate",
           "normalized_return", "flip_rate", "seed", "budget")


def label(row: Row, results: Results) -> str:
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
    seen: dict[str, None] = {}
    for r in results.rows:
        seen.setdefault(label(r, results))
    return list(seen)


def _grid(results: Results, head: list[str], cols: list[dict[str, Row]], text: Callable[[Row], str]) -> str:
    """A markdown table: one line per method, one column per ``cols`` entry (method label -> row),
    ``text(row)`` in each cell, the best mean return of each column in bold."""
    best = [max(r.mean_return for r in c.values()) if c else None for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in _methods(results):
        cells = [m]
        for c, top in zip(cols, best):
            r = c.get(m)
            cells.append("" if r is None else f"**{text(r)}**" if r.mean_return == top else text(r))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(r: Row) -> str:
    """Mean return (standard error) · normalised return (left out where it is undefined)."""
    raw = f"{r.mean_return:.2f} ({r.stderr:.2f})"
    return raw if math.isnan(r.normalized_return) else f"{raw} · {r.normalized_return:.2f}"


def _normalised(results: Results) -> bool:
    """Whether the normalised return is defined: the main policy is above the random policy benign."""
    return not any(math.isnan(r.normalized_return) for r in results.rows)


def _benign(results: Results) -> dict[str, Row]:
    return {label(r, results): r for r in results.rows if r.attack == "none"}


def _table(results: Results, target: str | None, attack: str) -> str:
    """Methods x (benign, ``attack`` at each eps): mean return (standard error) · normalised · success."""
    attacked = [r for r in results.rows if r.attack == attack and r.target == target]
    eps_values = sorted({r.eps for r in attacked})
    cols = [_benign(results)] + [{label(r, results): r for r in attacked if r.eps == e} for e in eps_values]
    head = ["method", "benign"] + [f"{attack_name(attack)} eps={e:g}" for e in eps_values]
    return _grid(results, head, cols, lambda r: f"{_cell(r)} · {100 * r.success_rate:.0f}%")


def _paper_table(results: Results, target: str, attacks: tuple[str, ...], eps: float) -> str:
    """The paper's table 1/2: methods x (benign, every attack at the study's eps), mean return (standard
    error) · normalised return."""
    cols = [_benign(results)] + [{label(r, results): r for r in results.rows if r.attack == a and r.target == target
                                  and r.eps == eps} for a in attacks]
    head = ["method", "benign"] + [attack_name(a) for a in attacks]
    return _grid(results, head, cols, _cell)


def _markdown(results: Results, program: ir.Program) -> str:
    exp = program.experiment
    parts = [
        f"# KPR study: {Path(results.program).name}",
        "",
        f"Environment `{results.env}`, budget `{results.budget}`, seed {results.seed}, device `{results.device}`, "
        f"{results.episodes} evaluation episodes per cell (the same seeded episodes for every method).",
        f"Random policy: mean return {results.random_return:.2f}.",
        "Machine: " + ", ".join(f"{k} {v}" for k, v in results.machine.items()) + ".",
        "",
        ("Normalised return: `(R - R_random) / (R_main_benign - R_random)`." if _normalised(results) else
         "Normalised return: undefined here (the main policy is not above the random policy benign), so the"
         " tables and figures give raw returns.") + " Best mean per column in bold. The tables per attack"
        " sweep eps; each of their cells: mean return (standard error) · normalised return · success rate.",
    ]
    for target in exp.targets:
        what = registry.TARGETS[target]
        parts += ["", f"## Table: every attack at eps = {exp.eps:g}, target = {target}", "",
                  f"Mean return (standard error) · normalised return over {results.episodes} episodes; {what}.", "",
                  _paper_table(results, target, exp.attacks, exp.eps)]
    for target in exp.targets:
        for attack in exp.attacks:
            parts += ["", f"## {attack_name(attack)}, target = {target}", "", f"Target {target}: {registry.TARGETS[target]}.", "",
                      _table(results, target, attack)]
    parts += ["", "## Training", "", "| artifact | figures |", "|---|---|"]
    for name, info in results.training.items():
        parts.append(f"| {name} | " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                                                for k, v in info.items()) + " |")
    parts += ["", "## Wall time of this invocation", "", "| stage | seconds |", "|---|---|"]
    parts += [f"| {k} | {v:.1f} |" for k, v in results.timings.items()]
    parts += ["", "Figures: " + ", ".join(f"`figures/{p}`" for p in _figure_names(results, program)), ""]
    return "\n".join(parts)


def _figure_names(results: Results, program: ir.Program) -> list[str]:
    exp = program.experiment
    names = ["fig4_bc.png", "fig4_de.png"]
    names += [f"return_vs_eps_{a}_{t}.png" for a in exp.attacks for t in exp.targets]
    names += [f"flip_rate_{t}.png" for t in exp.targets]
    return names + ["learning_curve_<policy>.png"]


def _learning_curve(name: str, curve: Path) -> bytes:
    import matplotlib.pyplot as plt

    metrics = read_metrics(curve)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, key in zip(axes, ("charts/episodic_return", "losses/td_loss")):
        ax.plot(metrics.get("global_step", []), metrics.get(key, []))
        ax.set_xlabel("environment steps")
        ax.set_title(key)
    fig.suptitle(name)
    return _png(fig)


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def _figures(results: Results, program: ir.Program) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exp = program.experiment
    attack, target = exp.attacks[0], exp.targets[0]
    rows = results.rows
    benign = _benign(results)
    hit = {label(r, results): r for r in rows if r.attack == attack and r.target == target and r.eps == exp.eps}
    out: dict[str, bytes] = {}

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, data, title in ((axes[0], benign, "B. benign"), (axes[1], hit, f"C. {attack_name(attack)} eps={exp.eps:g}")):
        names = list(data)
        ax.bar(range(len(names)), [data[n].mean_return for n in names], yerr=[data[n].stderr for n in names], capsize=3)
        ax.set_xticks(range(len(names)), names, rotation=35, ha="right", fontsize=8)
        ax.set_title(title)
        ax.axhline(results.random_return, color="grey", ls=":", lw=1, label="random policy")
    axes[0].set_ylabel("episode return")
    axes[0].legend(fontsize=8)
    out["fig4_bc.png"] = _png(fig)

    kpr_levels = [r for r in rows if r.method == "kpr" and r.attack == "none"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 4), sharey=True)
    for ax, cond, title in ((axes[0], "none", "D. benign"), (axes[1], attack, f"E. {attack_name(attack)} eps={exp.eps:g}")):
        vals = [next((r for r in rows if r.method == "kpr" and r.level == lv.level and r.attack == cond
                      and (cond == "none" or (r.target == target and r.eps == exp.eps))), None) for lv in kpr_levels]
        ax.bar([lv.level for lv in kpr_levels], [v.mean_return for v in vals], yerr=[v.stderr for v in vals], capsize=3)
        ax.set_title(title)
        ax.set_xlabel("knowledge level")
    axes[0].set_ylabel("KPR episode return")
    out["fig4_de.png"] = _png(fig)

    for a in exp.attacks:
        for t in exp.targets:
            fig, ax = plt.subplots(figsize=(6.5, 4.2))
            value = (lambda r: r.normalized_return) if _normalised(results) else (lambda r: r.mean_return)
            for m in _methods(results):
                pts = sorted((r.eps, value(r)) for r in rows if label(r, results) == m and r.attack == a and r.target == t)
                pts = [(0.0, value(benign[m]))] + pts
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=m)
            ax.set_xlabel("eps (L-inf)")
            ax.set_ylabel("normalised return" if _normalised(results) else "episode return")
            ax.set_title(f"{attack_name(a)}, target = {t}")
            ax.axhline(0 if _normalised(results) else results.random_return, color="grey", lw=0.8)
            ax.legend(fontsize=7)
            out[f"return_vs_eps_{a}_{t}.png"] = _png(fig)

    for t in exp.targets:
        fig, ax = plt.subplots(figsize=(7, 4))
        names = _methods(results)
        width = 0.8 / max(1, len(exp.attacks))
        for i, a in enumerate(exp.attacks):
            vals = [next((r.flip_rate for r in rows if label(r, results) == m and r.attack == a and r.target == t
                          and r.eps == exp.eps), 0.0) for m in names]
            ax.bar([j + i * width for j in range(len(names))], vals, width, label=attack_name(a))
        ax.set_xticks([j + 0.4 - width / 2 for j in range(len(names))], names, rotation=35, ha="right", fontsize=8)
        ax.set_ylabel(f"action-flip rate at eps={exp.eps:g}")
        ax.set_title(f"target = {t}")
        ax.set_ylim(0, 1.2)  # room above the bars for the legend
        ax.legend(fontsize=8, ncol=len(exp.attacks), loc="upper center")
        out[f"flip_rate_{t}.png"] = _png(fig)
    return out


def write_report(results: Results, program: ir.Program, run_dir: Path, curves: dict[str, Path]) -> None:
    """Everything of the module docstring; ``curves``: each trained policy's metrics CSV."""
    write_text_atomic(run_dir / "results.json", results.model_dump_json(indent=2) + "\n")
    write_text_atomic(run_dir / "results.csv", _csv(results))
    for name, data in _figures(results, program).items():
        write_bytes_atomic(run_dir / "figures" / name, data)
    for name, curve in curves.items():
        write_bytes_atomic(run_dir / "figures" / f"learning_curve_{name}.png", _learning_curve(name, curve))
    write_text_atomic(run_dir / "report.md", _markdown(results, program))
