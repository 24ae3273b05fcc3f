"""Where a `kprc run` of the gridworld study spends its time: one DQN training, one adversarial training,
and every evaluation cell, each measured in this process on one torch thread, and the stage each adds
up to on the budget's workers. Ratios and projections, no asserts.

    python -m benchmarks.bench_study [--run DIR] [--budget cpu] [--episodes N] [--dqn-steps N] [--only TEXT]

The cells are those of `runtime.study.evaluation` (every method benign and under every attack and
target at the study's eps), on the methods of the run directory ``--run``: its stored policies and
fusion models are reused (copy a finished run's ``policies/``, ``logs/`` and ``fusion/`` there), what
is missing is trained first, as `kprc run` would. A cell's cost depends on the trained policies
(episode lengths, how soon Square fools a sample), so the figures are only those of that run. The DQN
figures time ``--dqn-steps`` environment steps (past ``learning_starts``) and scale them to the
budget's ``total_steps``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch

from kprlang import compile_file
from runtime.envs import MAIN_REWARD, GoalGridAdapter
from runtime.learn.adversarial import AdversarialConfig, UnionAdversary
from runtime.learn.dqn import train_dqn
from runtime.exec.executor import init_worker
from runtime.study import evaluation as ev
from runtime.study.data import collect, fit_state_encoder
from runtime.study.models import build_methods
from runtime.study.plan import make_plan
from runtime.study.policies import train_policies

KPR_FILE = Path(__file__).resolve().parent.parent / "knowledge" / "goalgrid.kpr"


def time_dqn(plan, steps: int) -> tuple[float, float]:
    """Seconds per environment step, once learning has started, of a plain and of an adversarial
    training: the clock between the first and the last training-curve row past ``learning_starts``."""
    adapter = GoalGridAdapter({"size": 7, "max_steps": 30})
    make = lambda n, rng: adapter.make(MAIN_REWARD, n, rng)  # noqa: E731
    config = plan.budget.dqn
    short = dataclasses.replace(config, total_steps=config.learning_starts + steps)
    out = []
    for adversarial in (False, True):
        adversary = UnionAdversary(AdversarialConfig(eps=plan.exp.eps, seed=1, settings=plan.budget.attacks)) \
            if adversarial else None
        rows: list[tuple[int, float]] = []
        train_dqn(make, short, adversary=adversary, log_rows=20,
                  log=lambda step, _: rows.append((step, time.perf_counter())))
        rows = [r for r in rows if r[0] > config.learning_starts + config.num_envs]
        (s0, t0), (s1, t1) = rows[0], rows[-1]
        out.append((t1 - t0) / max(s1 - s0, 1))
    return out[0], out[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="runs/bench-study", help="run directory whose artifacts are reused")
    ap.add_argument("--budget", default="cpu")
    ap.add_argument("--episodes", type=int, default=None, help="evaluation episodes per cell (default: the budget's)")
    ap.add_argument("--dqn-steps", type=int, default=51_200, help="environment steps timed per training (0: skip)")
    ap.add_argument("--only", default=None, help="time only the cells whose name contains this text")
    args = ap.parse_args()
    torch.set_num_threads(1)
    program = compile_file(str(KPR_FILE)).program
    plan = make_plan(program, out=args.run, budget=args.budget, episodes=args.episodes)
    b, workers = plan.budget, plan.budget.train_workers
    print(f"budget {b.name}: {plan.n_eval} episodes per cell, {workers} workers, one torch thread per process")

    if args.dqn_steps:
        plain, adversarial = time_dqn(plan, args.dqn_steps)
        n_plain = 1 + len(plan.aux_names) + b.ensemble_size - 1
        t_plain, t_adv = plain * b.dqn.total_steps, adversarial * b.dqn.total_steps
        print(f"DQN: {t_plain:7.1f} s per plain training ({b.dqn.total_steps} steps, {plain * 1e6:.1f} us/step), "
              f"adversarial x{adversarial / plain:.1f} = {t_adv:.1f} s")
        print(f"  policies stage: {n_plain} plain + 1 adversarial on {workers} workers "
              f"~ {max((n_plain * t_plain + t_adv) / workers, t_adv):.0f} s")

    t0 = time.perf_counter()
    policies = train_policies(plan)
    data = collect(plan, policies)
    encoder = fit_state_encoder(plan, data)
    methods, _ = build_methods(plan, policies, data, encoder)
    print(f"policies and fusion models ready in {time.perf_counter() - t0:.1f} s (reused where stored)")
    init_worker(ev.EvalContext(methods=methods, main=methods[0].decider.net, adapter=plan.adapter,
                         reward=program.main.reward, n_eval=plan.n_eval, eval_seed=plan.seed_of("eval"),
                         seed=plan.seed, device="cpu", attacks=b.attacks), [])
    exp = plan.exp
    conditions = [("none", None)] + [(a, t) for a in exp.attacks for t in exp.targets]
    cells: list[tuple[str, str, float]] = []
    for i, m in enumerate(methods):
        for attack, target in conditions:
            if m.method == "main" and target == "self":
                continue  # the same cell as target = main
            name = f"{m.decider.name} {attack} {target or ''}".strip()
            if args.only and args.only not in name:
                continue
            cell = ev.EvalCell(method=i, attack=attack, eps=exp.eps, target=target, artifact=None)
            t0 = time.perf_counter()
            ev._evaluate((cell,))
            cells.append((name, attack, time.perf_counter() - t0))
            print(f"  {cells[-1][2]:7.2f} s  {name}", flush=True)
    total = sum(c[2] for c in cells)
    print(f"evaluation: {len(cells)} cells, {total:.1f} s on one thread ~ {total / workers:.0f} s on {workers} workers")
    for attack in ["none", *exp.attacks]:
        share = sum(c[2] for c in cells if c[1] == attack)
        print(f"  {attack:<7} {share:7.1f} s  {share / total:6.1%}")
    for name, _, seconds in sorted(cells, key=lambda c: -c[2])[:5]:
        print(f"  slowest: {seconds:7.2f} s  {seconds / total:6.1%}  {name}")


if __name__ == "__main__":
    main()
