"""The report's figures, as matplotlib (Agg) PNG bytes, one function per figure:

* ``fig4_bc.png`` (`methods_figure`): each method's return, benign (figure 4 B) and under the study's
  first attack at its eps with ``target = main`` (figure 4 C; an experiment without that target: its
  first one);
* ``fig4_de.png`` (`levels_figure`): KPR's return per knowledge level, benign and attacked so (figure 4 D/E);
* ``return_vs_eps_<attack>_<target>.png`` (`return_vs_eps_figure`): the return of every method against
  eps, normalised where normalisation is defined;
* ``flip_rate_<target>.png`` (`flip_rate_figure`): the fraction of decisions each attack changed, per
  method, at the study's eps;
* ``learning_curve_<policy>.png`` (`learning_curve_figure`): a trained policy's episodic return and loss
  (DQN's TD loss, PPO's value loss) against env steps (Atari: emulator frames); ``learning_curves.png``
  (`learning_curves_figure`): every policy's return, one panel per task.

The bar figures share one `BarStyle`: bars grow from the random policy's return (0 when normalised),
their error bars are the interval over seeds, a sampled level's range over its draws, or the standard
error over episodes.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kprlang import ir
from runtime.exec.logs import read_metrics
from runtime.report.labels import (attack_name, benign, caption, figure_target, label, method_labels, normalised,
                                   rows_by_cell)
from runtime.results import Cell, Results, Row, Summary

MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
LINES = ("-", "--", "-.", ":")
CURVE_COLUMNS = 4
"""Panels per row of ``learning_curves.png`` (19 panels in one row made an 8,316-pixel-wide strip)."""


def figure_names(program: ir.Program) -> list[str]:
    """The figures a study of ``program`` draws (``<policy>``: one per trained policy)."""
    exp = program.experiment
    names = ["fig4_bc.png", "fig4_de.png"]
    names += [f"return_vs_eps_{a}_{t}.png" for a in exp.attacks for t in exp.targets]
    names += [f"flip_rate_{t}.png" for t in exp.targets]
    return names + ["learning_curve_<policy>.png", "learning_curves.png"]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=110)
    _pyplot().close(fig)
    return buf.getvalue()


def method_colours(results: Results) -> dict[str, str]:
    """One colour per method label, the same in every figure (matplotlib's tab10, then tab20)."""
    import matplotlib

    names = method_labels(results)
    cmap = matplotlib.colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {m: matplotlib.colors.to_hex(cmap(i % cmap.N)) for i, m in enumerate(names)}


@dataclass(frozen=True)
class BarStyle:
    """How the bar figures of one study draw a cell: its score, its error bar and the floor."""

    rows: dict[Cell, Row]
    seeds: bool
    """Several study seeds: error bars are the intervals over seeds."""
    scale: float
    """1 / (main's benign return - random's) where returns are normalised, else 1: a row's standard error
    in the plotted unit."""
    floor: float
    """Where bars start: the random policy's return (0 when normalised), so a longer bar is better."""
    ylabel: str
    title: str
    """The caption and what the error bars are."""

    @classmethod
    def of(cls, results: Results) -> BarStyle:
        rows, seeds, norm = rows_by_cell(results), len(results.seeds) > 1, normalised(results)
        main = rows.get(Cell("main", None, "none", 0.0, None))
        scale = 1.0 / (main.mean_return - results.random_return) if norm and main is not None else 1.0
        errors = ("error bars: 95% bootstrap interval over seeds" if seeds else
                  "error bars: standard error over episodes (a sampled level: the range of its draws)")
        return cls(rows, seeds, scale, 0.0 if norm else results.random_return,
                   "normalised return" if norm else "episode return", f"{caption(results)}; {errors}")

    def bar(self, c: Summary) -> tuple[float, tuple[float, float]]:
        """The plotted score and its error bar (below, above): the interval over seeds (several seeds),
        the range over a sampled level's draws (one seed), or the standard error over episodes."""
        if self.seeds:
            return c.mean, (c.mean - c.ci_low, c.ci_high - c.mean)
        if c.draw_means:
            return c.mean, (c.mean - min(c.draw_means), max(c.draw_means) - c.mean)
        stderr = self.rows[c.cell].stderr * self.scale
        return c.mean, (stderr, stderr)

    def bars(self, ax: Any, cells: list[Summary], names: list[str], colour: list[str] | None = None) -> None:
        vals = [self.bar(c) for c in cells]
        ax.bar(range(len(cells)), [v - self.floor for v, _ in vals], bottom=self.floor,
               yerr=[[e[0] for _, e in vals], [e[1] for _, e in vals]], capsize=3, color=colour)
        ax.set_xticks(range(len(cells)), names, rotation=35, ha="right", fontsize=8)

    def baseline(self, ax: Any) -> None:
        ax.axhline(self.floor, color="grey", ls=":", lw=1, label=f"random policy ({self.floor:.3g})")


def methods_figure(results: Results, exp: ir.Experiment) -> bytes:
    """``fig4_bc.png``: every method benign (B) and under the first attack at the study's eps (C)."""
    style, colours = BarStyle.of(results), method_colours(results)
    attack, target = exp.attacks[0], figure_target(exp)
    hit = {label(c, results): c for c in results.summary if c.attack == attack and c.target == target and c.eps == exp.eps}
    fig, axes = _pyplot().subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, cells, title in ((axes[0], benign(results), "B. benign"),
                             (axes[1], hit, f"C. {attack_name(attack)} eps={exp.eps:g}, target = {target}")):
        style.bars(ax, list(cells.values()), list(cells), [colours[m] for m in cells])
        ax.set_title(title)
        style.baseline(ax)
    axes[0].set_ylabel(style.ylabel)
    axes[0].legend(fontsize=8)
    fig.suptitle(style.title, fontsize=9)
    return _png(fig)


def levels_figure(results: Results, exp: ir.Experiment) -> bytes:
    """``fig4_de.png``: KPR per knowledge level, benign (D) and under the first attack (E); a sampled
    level's draws as dots (each draw's mean over seeds)."""
    style = BarStyle.of(results)
    attack, target = exp.attacks[0], figure_target(exp)
    levels = [name for name in exp.levels if any(c.method == "kpr" and c.level == name for c in results.summary)]
    fig, axes = _pyplot().subplots(1, 2, figsize=(9, 4), sharey=True)
    for ax, cond, title in ((axes[0], "none", "D. benign"), (axes[1], attack, f"E. {attack_name(attack)} eps={exp.eps:g}")):
        cells = [next(c for c in results.summary if c.method == "kpr" and c.level == name and c.attack == cond
                      and (cond == "none" or (c.target == target and c.eps == exp.eps))) for name in levels]
        style.bars(ax, cells, levels)
        for i, c in enumerate(cells):
            if c.draw_means:
                ax.scatter([i] * len(c.draw_means), c.draw_means, color="black", s=12, zorder=3)
        ax.set_title(title + ("" if cond == "none" else f", target = {target}"))
        ax.set_xlabel("knowledge level")
        style.baseline(ax)
    axes[0].set_ylabel("KPR " + style.ylabel + " (dots: draws)")
    axes[0].legend(fontsize=8)
    fig.suptitle(style.title, fontsize=9)
    return _png(fig)


def return_vs_eps_figure(results: Results, attack: str, target: str) -> bytes:
    """``return_vs_eps_<attack>_<target>.png``: each method's score against eps, from its benign score at
    eps 0; lines that coincide stay apart by their markers and dashes."""
    style, colours, start = BarStyle.of(results), method_colours(results), benign(results)
    fig, ax = _pyplot().subplots(figsize=(7.5, 4.4))
    for k, m in enumerate(method_labels(results)):
        pts = sorted((c.eps, c.mean) for c in results.summary if label(c, results) == m and c.attack == attack
                     and c.target == target)
        if not pts:
            continue
        pts = [(0.0, start[m].mean)] + pts
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=MARKERS[k % len(MARKERS)],
                ls=LINES[k % len(LINES)], color=colours[m], label=m, alpha=0.85)
    ax.set_xlabel("eps (L-inf)")
    ax.set_ylabel(style.ylabel + (" (mean over seeds)" if style.seeds else ""))
    ax.set_title(f"{attack_name(attack)}, target = {target}; {caption(results)}", fontsize=9)
    style.baseline(ax)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    return _png(fig)


def flip_rate_figure(results: Results, exp: ir.Experiment, target: str) -> bytes:
    """``flip_rate_<target>.png``: per method, the fraction of decisions each attack changed at the
    study's eps (the mean over the cell's rows)."""
    names = [m for m in method_labels(results) if any(label(c, results) == m and c.target == target
                                                      for c in results.summary)]
    width = 0.8 / max(1, len(exp.attacks))
    fig, ax = _pyplot().subplots(figsize=(7, 4))
    for i, a in enumerate(exp.attacks):
        vals = [np.mean([r.flip_rate for r in results.rows if label(r, results) == m and r.attack == a
                         and r.target == target and r.eps == exp.eps] or [0.0]) for m in names]
        ax.bar([j + i * width for j in range(len(names))], vals, width, label=attack_name(a))
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(names))], names, rotation=35, ha="right", fontsize=8)
    ax.set_ylabel(f"decisions changed at eps={exp.eps:g}")
    ax.set_title(f"target = {target}; {caption(results)}", fontsize=9)
    ax.set_ylim(0, 1)  # a rate: the legend sits outside, not above 1
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    return _png(fig)


def learning_curve_figure(name: str, curve: Path, frame_skip: int = 1) -> bytes:
    """Episodic return and the loss against training steps (emulator frames where ``frame_skip`` > 1)."""
    metrics = read_metrics(curve)
    steps = [frame_skip * x for x in metrics.get("global_step", [])]
    loss = next((k for k in ("losses/td_loss", "losses/value_loss") if k in metrics), None)  # DQN's, PPO's
    fig, axes = _pyplot().subplots(1, 2, figsize=(9, 3.5))
    for ax, key in zip(axes, ("charts/episodic_return", loss)):
        if key is not None and key in metrics:  # rows without a finished episode (NaN) are left out, not gaps
            pts = [(x, y) for x, y in zip(steps, metrics[key]) if not math.isnan(y)]
            ax.plot([x for x, _ in pts], [y for _, y in pts], marker="." if len(pts) < 3 else None, label=key)
        ax.set_xlabel("emulator frames (all envs)" if frame_skip > 1 else "agent steps (all envs)")
        ax.set_ylabel(key or "no loss logged")
    fig.suptitle(f"{name}: training curve (CleanRL's metric names)")
    return _png(fig)


def learning_curves_figure(curves: dict[str, Path], frame_skip: int = 1, title: str = "") -> bytes:
    """Every trained policy's episodic return against training frames (agent steps when ``frame_skip`` is
    1), one panel per task: the main task's seeds and its adversarial copy share a panel."""
    panels: dict[str, list[str]] = {}
    for name in sorted(curves):
        panels.setdefault(name.split("-")[0], []).append(name)
    cols = min(CURVE_COLUMNS, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, grid = _pyplot().subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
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


def draw_figures(results: Results, program: ir.Program, curves: dict[str, Path]) -> dict[str, bytes]:
    """Every figure of the module docstring as PNG bytes by file name; ``curves``: each trained
    policy's metrics CSV. The bulk of the report stage's time (matplotlib)."""
    exp = program.experiment
    out = {"fig4_bc.png": methods_figure(results, exp), "fig4_de.png": levels_figure(results, exp)}
    out.update({f"return_vs_eps_{a}_{t}.png": return_vs_eps_figure(results, a, t) for a in exp.attacks
                for t in exp.targets})
    out.update({f"flip_rate_{t}.png": flip_rate_figure(results, exp, t) for t in exp.targets})
    frame_skip = int(program.env.params.get("frame_skip", 1))
    out.update({f"learning_curve_{name}.png": learning_curve_figure(name, curve, frame_skip)
                for name, curve in curves.items()})
    if curves:
        out["learning_curves.png"] = learning_curves_figure(curves, frame_skip, caption(results))
    return out
