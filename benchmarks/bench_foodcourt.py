"""The food court's main policy as the study trains it, measured in one run: the scripted expert's,
the clone's (cross-entropy on the expert's demonstrations and DAgger rounds), the DQN-refined policy's and a random
policy's completion rate and mean return over the same seeded episodes, and the wall time of each
stage (one torch thread, as a study worker trains).

    python -m benchmarks.bench_foodcourt [--budget cpu] [--episodes 200] [--seed 0]

The policy is trained exactly as `kprc run knowledge/foodcourt.kpr --budget B` trains its main task
(the budget's `BCConfig` and DQN preset, the study's seed derivation), so its figures are those of the
study's main policy.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from kprlang.compiler import compile_file
from runtime.study.budgets import FAMILIES
from runtime.study.episodes import RandomDecider, run_episodes
from runtime.learn.bc import DemonstrationLoss, pretrain
from runtime.learn.dqn import train_dqn
from runtime.fusion.methods import PolicyMethod
from runtime.study.plan import make_plan
from runtime.study.policies import train_job

ROOT = Path(__file__).parent.parent


class Expert:
    """The env's own scripted expert as a decider (it reads the env's state, not the observation)."""

    def __init__(self, env) -> None:
        self.env = env

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(self.env.expert_actions()[~self.env.done])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", default="cpu", choices=sorted(FAMILIES["foodcourt"]))
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    program = compile_file(ROOT / "knowledge" / "foodcourt.kpr").program
    plan = make_plan(program, out="/tmp/bench_foodcourt", budget=args.budget, seed=args.seed)
    job = train_job(plan, program.main)
    adapter, config, bc = plan.adapter, job.config, job.bc
    make_env = lambda n, rng: adapter.make(job.reward, n, rng)  # noqa: E731

    def evaluate(decider_of) -> tuple[float, float]:
        env = adapter.make(job.reward, args.episodes, 12_345, autoreset=False)
        stats = run_episodes(decider_of(env), env, adapter.success)
        return float(stats.success.mean()), stats.mean

    t0 = time.perf_counter()
    spec = config.network_spec(adapter.observation_space.shape, adapter.n_actions)
    clone, demos, info = pretrain(spec, make_env, bc, config.seed)
    t1 = time.perf_counter()
    refined, _ = train_dqn(make_env, config, init=clone, extra_loss=DemonstrationLoss(demos, bc, config.seed))
    t2 = time.perf_counter()
    print(f"budget {args.budget}: {bc.episodes} expert episodes ({info['demo_steps']} steps) and {bc.dagger_rounds} DAgger "
          f"rounds ({demos.dagger_states} states; clone completed {info['clone_success']} of their episodes), "
          f"{info['updates']} cloning steps ({t1 - t0:.0f} s, accuracy on every labelled state {info['accuracy']:.3f}), "
          f"DQN refinement {config.total_steps} env steps ({t2 - t1:.0f} s)")
    print(f"{'policy':<10} completion  mean return   (over {args.episodes} seeded episodes, max {adapter.max_episode_steps} steps)")
    for name, decider_of in (("expert", Expert), ("clone", lambda env: PolicyMethod("clone", clone)),
                             ("refined", lambda env: PolicyMethod("refined", refined)),
                             ("random", lambda env: RandomDecider(adapter.n_actions, 0))):
        completion, mean = evaluate(decider_of)
        print(f"{name:<10} {100 * completion:9.1f}%  {mean:11.2f}")


if __name__ == "__main__":
    main()
