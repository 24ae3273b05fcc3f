"""Is a method's adaptive (``target = self``) row its worst case? Attack it through other differentiable
paths (surrogates) and compare, on the run's own evaluation episodes.

    python -m benchmarks.surrogate_check RUN_DIR [--method kpr_members] [--level high] [--episodes 200]
                                          [--seed S] [--leaf-only]

A defence whose ``target = self`` figure is high only because its own gradient is a poor guide (a
non-differentiable vote, saturated softmaxes) falls under an attack computed on another path. For the
chosen method of a finished run (``--seed``: one of its study seeds, default the first), FGSM and PGD at
the study's eps (the budget's attack settings, the study's attack seeds) are computed on each victim and
the method decides on the perturbed observation:

* ``self``: the method's own path (`runtime.fusion.methods` ``logits``), what the study's ``target = self`` uses;
* ``main``: the main policy (the study's ``target = main``);
* ``ensemble``: the ensemble's mean logits (the run's seeds), where the run trained them;
* ``leaves``: for a KPR network, the sum of its leaves' log-probabilities (every leaf moved at once); for
  the ensemble, the sum of its members';
* ``formulas``: for a KPR network, the mean log-probability of all its formulas (not only the kept 3).

``--leaf-only`` (a control for a KPR network with a main leaf, ``kpr_members``): decide by the argmax of
that leaf alone (the ensemble's mean distribution, a soft-vote ensemble), with the same victims, so that
what the formulas add to it is measured on the same episodes and attack draws.

Printed per (attack, victim): mean return (standard error), success rate, the fraction of decisions
changed. A method's robust figure is the lowest of its rows.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from kprlang import compile_file
from runtime.api import RunDirError, list_policies, load_policy
from runtime.attacks import make_attack
from runtime.study.episodes import run_episodes
from runtime.fusion.methods import EnsembleMethod, KPRMethod, PolicyMethod, aux_distributions
from runtime.results import Results
from runtime.exec.store import derive_seed
from runtime.study.plan import make_plan


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--method", default="kpr_members")
    ap.add_argument("--level", default=None)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--attacks", default="fgsm,pgd")
    ap.add_argument("--seed", type=int, default=None, help="the study seed (default: the run's first)")
    ap.add_argument("--leaf-only", action="store_true", help="decide by the main leaf alone (a control)")
    args = ap.parse_args(argv)
    try:
        check(args)
    except RunDirError as e:  # a wrong run directory, method, level or seed: said, not a traceback
        raise SystemExit(f"surrogate_check: {e}") from None


def check(args: argparse.Namespace) -> None:
    """Print the benign row, then one row per (attack, victim), for the method ``args`` names."""
    torch.set_num_threads(1)
    refs = list_policies(args.run_dir)  # a finished run, or a RunDirError saying why not
    policy = load_policy(args.run_dir, args.method, args.level, seed=args.seed)
    seed = policy.seed
    results = Results.model_validate_json((args.run_dir / "results.json").read_text())
    program = compile_file(results.source.program).program
    plan = make_plan(program, out=args.run_dir, budget=results.budget, episodes=args.episodes, seeds=(seed,))
    decider = policy.decider
    victims = {"self": decider.logits, "main": load_policy(args.run_dir, "main", seed=seed).decider.logits}
    if any(ref.method == "ensemble" for ref in refs):
        victims["ensemble"] = load_policy(args.run_dir, "ensemble", seed=seed).decider.logits
    if args.leaf_only:
        if not (isinstance(decider, KPRMethod) and decider.fusion.main_leaf):
            raise SystemExit(f"--leaf-only needs a KPR network with a main leaf (kpr_members), not {args.method}")
        leaf = decider.aux[0]
        decider = PolicyMethod("main leaf", leaf)
        victims["self"] = decider.logits
        victims["leaves"] = lambda x: aux_distributions(leaf.members, x).clamp_min(1e-12).log().sum(dim=1)
    elif isinstance(decider, KPRMethod):
        victims["leaves"] = lambda x: aux_distributions(decider.aux, x).clamp_min(1e-12).log().sum(dim=1)
        victims["formulas"] = lambda x: decider.formula_probs(x).clamp_min(1e-12).log().mean(dim=1)
    elif isinstance(decider, EnsembleMethod):
        victims["leaves"] = lambda x: aux_distributions(decider.members, x).clamp_min(1e-12).log().sum(dim=1)
    eps, eval_seed = program.experiment.eps, plan.seed_of("eval")
    print(f"{args.run_dir}: {policy!r}{' (its main leaf alone)' * args.leaf_only}, eps {eps}, {args.episodes} "
          f"episodes (eval seed {eval_seed})")
    benign = run_episodes(decider, plan.adapter.make(program.main.reward, args.episodes, eval_seed, autoreset=False),
                          plan.adapter.success)
    print(f"{'benign':>6} {'':>9}: {benign.mean:7.2f} ({benign.stderr:.2f})  success {benign.success.mean():.2f}")
    for attack in args.attacks.split(","):
        for name, victim in victims.items():
            attacker = make_attack(attack, eps, torch.Generator().manual_seed(derive_seed(plan.seed, attack, eps)),
                                   plan.budget.attacks)
            env = plan.adapter.make(program.main.reward, args.episodes, eval_seed, autoreset=False)
            s = run_episodes(decider, env, plan.adapter.success, lambda x: attacker(victim, x))
            print(f"{attack:>6} {name:>9}: {s.mean:7.2f} ({s.stderr:.2f})  success {s.success.mean():.2f}  "
                  f"flipped {s.flip_rate:.2f}")


if __name__ == "__main__":
    main()
