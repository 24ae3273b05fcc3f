"""PPO's speed on Road Runner through the study's Atari adapter, measured in one run: training agent
steps/s, the rollout's (policy inference + env) steps/s, the learner's share of the time, the env alone
with random actions (the ceiling), and the ratio to CleanRL's ``ppo_atari_envpool.py``.

    python -m benchmarks.bench_ppo [--updates 8] [--threads 1] [--env-steps 2048] [--cleanrl "COMMAND"]

``--cleanrl``: a shell command that runs CleanRL's ``ppo_atari_envpool.py`` (for instance ``python
ppo_atari_envpool.py --env-id RoadRunner-v5 --total-timesteps 16384 --no-cuda`` in an environment with
envpool); it runs right after our training and its last ``SPS: N`` line is the reference of the ratio,
measured in the same run. Without it the ratio is against `CLEANRL_SPS`, a figure measured before.

CleanRL's settings (`runtime.learn.ppo.PPOConfig`'s defaults: 8 envs x 128 steps, 4 epochs x 4
minibatches, Nature CNN); the training figures exclude making and resetting the envs. One torch thread
by default, as the study trains (one thread per worker process). The load average is printed before
and after: the machines are shared, and beside a busy neighbour a 2-thread run is several times slower
(measured: the env's frame resize alone went from 0.7 ms to 35 ms a step).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import time

import numpy as np
import torch

from kprlang.ir import Event, Reward, RewardTerm
from kprlang.vocab import ROADRUNNER
from runtime.envs import ADAPTERS
from runtime.learn.ppo import PPOConfig, train_ppo

CLEANRL_SPS = 374.0
"""CleanRL's ``ppo_atari_envpool.py`` on these 2-core machines (agent steps/s, the brief's reference;
on 2026-12-15 CleanRL measured 377 and 379 run alone, 366 and 383 through ``--cleanrl``)."""
SCORE = Reward(terms=(RewardTerm(coef=1.0, event=Event(name="score", args={})),))
"""Road Runner's main task: the game's score."""


def cleanrl_sps(command: str) -> float:
    """Run ``command`` (CleanRL's script) and return the last ``SPS: N`` it printed; a SystemExit naming
    the command if it fails or prints none."""
    done = subprocess.run(command, shell=True, capture_output=True, text=True)
    found = re.findall(r"^SPS: (\d+(?:\.\d+)?)", done.stdout, flags=re.MULTILINE)
    if done.returncode != 0 or not found:
        tail = (done.stdout + done.stderr).strip().splitlines()[-5:]
        raise SystemExit(f"--cleanrl {command!r}: exit {done.returncode}, no 'SPS: N' line\n" + "\n".join(tail))
    return float(found[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=8, help="PPO updates of 1024 agent steps")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--env-steps", type=int, default=2048, help="agent steps of the env-alone measurement")
    ap.add_argument("--cleanrl", metavar="COMMAND", default=None,
                    help="shell command running CleanRL's ppo_atari_envpool.py: the ratio's reference, measured in this run")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    adapter = ADAPTERS["roadrunner"]({p.name: p.default for p in ROADRUNNER.params})
    print(f"load average before: {os.getloadavg()}; torch threads {args.threads}")

    config = PPOConfig(total_steps=args.updates * PPOConfig().batch_size)
    env = adapter.make(SCORE, config.num_envs, np.random.default_rng(0))
    env.reset()
    rng = np.random.default_rng(1)
    t0 = time.perf_counter()
    for _ in range(args.env_steps // config.num_envs):
        env.step(rng.integers(adapter.n_actions, size=config.num_envs))
    env_sps = args.env_steps / (time.perf_counter() - t0)

    _, info = train_ppo(lambda n, g: adapter.make(SCORE, n, g), config)
    reference, where = CLEANRL_SPS, "measured before, not in this run"
    if args.cleanrl:
        reference, where = cleanrl_sps(args.cleanrl), "measured in this run, after ours"
    loop = info["rollout_seconds"] + info["learn_seconds"]
    sps = info["global_step"] / loop
    print(f"env alone, random actions:   {env_sps:8.1f} agent steps/s ({args.env_steps} steps, {config.num_envs} envs)")
    print(f"rollout (inference + env):   {info['global_step'] / info['rollout_seconds']:8.1f} agent steps/s")
    print(f"PPO training:                {sps:8.1f} agent steps/s ({info['updates']} updates, "
          f"{info['global_step']} steps in {loop:.1f} s; {info['seconds']:.1f} s with env setup)")
    print(f"learner's share of the time: {info['learn_seconds'] / loop:8.1%}")
    print(f"CleanRL's ppo_atari_envpool.py: {reference:8.1f} agent steps/s ({where})")
    print(f"against CleanRL:             {sps / reference:8.2f}x (env alone: {env_sps / reference:.2f}x)")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
