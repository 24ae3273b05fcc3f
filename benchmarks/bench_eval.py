"""Attacked evaluation against its arithmetic floor, measured in one run: decisions/s of the study's
evaluation loop (`runtime.study.episodes.run_episodes`) on Road Runner for each attack, beside the most that
the network passes it needs would allow.

    python -m benchmarks.bench_eval [--batch 4,20] [--frames 400] [--threads 1] [--attacks none,fgsm,pgd,jitter,square]

For one batch of B episodes (the study's cell: its ``n_eval`` episodes step together), each decision
step of an attacked cell needs, at the least, the attack's passes of the victim at batch B (FGSM 1
forward+backward, PGD and Jitter ``steps`` of them, Square ``n_queries`` forwards; `AttackSettings`'
defaults, the paper's) and two forwards of the method (its decision on the attacked observation, and on
the clean one to count flips); a benign step needs one forward. With ``t_fb(B)`` and ``t_f(B)`` the
measured times of one forward+backward and one forward of the Nature CNN at batch B::

    floor(B) = B / (passes_fb * t_fb(B) + passes_f * t_f(B))      decisions/s

and the env's own step time (ALE, resize, frame stack) is measured apart and reported as its share of
the loop. The per-sample pass times at each batch say what batching more episodes (or several cells,
methods) into one pass could gain: on a CPU a pass's cost grows nearly in proportion to the batch, on a
GPU it does not. Printed per (batch, attack): measured decisions/s, the floor, their ratio (1.0: the loop costs
nothing beyond its passes) and the env's share; then, for the attacks a study joins across cells
(`runtime.attacks.JOINABLE`), ``--join`` cells of that batch run joined as the study runs them
(`runtime.study.episodes.run_joined`, up to `runtime.study.evaluation.JOINED_EPISODES` episodes a job): their
decisions/s and the speed-up over one cell at a time, measured in the same run. The victim is a seeded, untrained Nature CNN (a pass
costs the same whatever its weights); episodes are capped at ``--frames`` so every one lasts about as
long.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from benchmarks.bench_ppo import SCORE
from kprlang.vocab import ROADRUNNER
from runtime.attacks import JOINABLE, AttackSettings, joined, make_attack
from runtime.envs import ADAPTERS
from runtime.study.episodes import run_episodes, run_joined
from runtime.fusion.methods import PolicyMethod
from runtime.policy.checkpoint import build_network
from runtime.study.evaluation import JOINED_EPISODES


def passes(attack: str, settings: AttackSettings) -> tuple[int, int]:
    """(forward+backward passes, forward passes) one decision step of a cell needs at the least."""
    if attack == "none":
        return 0, 1
    if attack == "square":
        return 0, settings.of("square")["n_queries"] + 2
    return settings.forwards(attack), 2


def pass_times(net: torch.nn.Module, batch: int, repeats: int = 20) -> tuple[float, float]:
    """Median seconds of one forward (no grad) and one forward+backward to the input at ``batch``."""
    x = torch.rand(batch, 4, 84, 84, generator=torch.Generator().manual_seed(0))

    def forward() -> None:
        with torch.no_grad():
            net(x)

    def forward_backward() -> None:
        xg = x.clone().requires_grad_(True)
        torch.autograd.grad(net(xg).logsumexp(dim=1).sum(), xg)

    out = []
    for fn in (forward, forward_backward):
        fn()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        out.append(statistics.median(times))
    return out[0], out[1]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", default="4,20", help="episodes per cell (the Atari cpu budget evaluates 4)")
    ap.add_argument("--frames", type=int, default=400, help="emulator frames per episode (cap)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--attacks", default="none,fgsm,pgd,jitter,square")
    ap.add_argument("--eps", type=float, default=0.002)
    ap.add_argument("--join", type=int, default=None,
                    help="cells joined per job (default: as the study joins them, JOINED_EPISODES // batch)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    settings = AttackSettings()
    adapter = ADAPTERS["roadrunner"]({**{p.name: p.default for p in ROADRUNNER.params}, "max_episode_frames": args.frames})
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = build_network({"arch": "nature_cnn", "in_shape": [4, 84, 84], "n_actions": adapter.n_actions}).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    policy = PolicyMethod("main", net)
    print(f"load average before: {os.getloadavg()}; torch threads {args.threads}; episodes capped at {args.frames} frames")
    print(f"{'batch':>5} {'attack':<7} {'measured/s':>10} {'floor/s':>9} {'ratio':>6} {'env share':>9}")
    for batch in (int(b) for b in args.batch.split(",")):
        t_f, t_fb = pass_times(net, batch)
        env = adapter.make(SCORE, batch, 0)
        env.reset()
        rng = np.random.default_rng(0)
        t0, n = time.perf_counter(), 50
        for _ in range(n):
            env.step(rng.integers(adapter.n_actions, size=batch))
        t_env = (time.perf_counter() - t0) / n
        print(f"batch {batch}: forward {1e3 * t_f:.2f} ms ({1e3 * t_f / batch:.3f} ms a sample), forward+backward "
              f"{1e3 * t_fb:.2f} ms ({1e3 * t_fb / batch:.3f} ms a sample), env step {1e3 * t_env:.2f} ms")
        for attack in args.attacks.split(","):
            perturb = None
            if attack != "none":
                attacker = make_attack(attack, args.eps, torch.Generator().manual_seed(0), settings)
                perturb = lambda x, a=attacker: a(net, x)
            t0 = time.perf_counter()
            stats = run_episodes(policy, adapter.make(SCORE, batch, 1, autoreset=False), adapter.success, perturb)
            seconds = time.perf_counter() - t0
            steps = stats.decisions / batch  # vector steps (every episode lasts about as long)
            n_fb, n_f = passes(attack, settings)
            floor = batch / (n_fb * t_fb + n_f * t_f)
            measured = stats.decisions / seconds
            print(f"{batch:>5} {attack:<7} {measured:>10.1f} {floor:>9.1f} {measured / floor:>6.2f} "
                  f"{steps * t_env / seconds:>9.0%}", flush=True)
            k = args.join if args.join is not None else max(1, JOINED_EPISODES // batch)
            if attack in JOINABLE and k > 1:
                attackers = [make_attack(attack, args.eps, torch.Generator().manual_seed(0), settings) for _ in range(k)]
                envs = [adapter.make(SCORE, batch, 1, autoreset=False) for _ in range(k)]
                t0 = time.perf_counter()
                together = run_joined([policy] * k, envs, adapter.success,
                                      lambda x, rows, a=attackers: joined(a, rows)(net, x))
                rate = sum(s.decisions for s in together) / (time.perf_counter() - t0)
                print(f"{batch:>5} {attack:<7} {rate:>10.1f}  {k} cells joined: {rate / measured:.2f}x one cell at a time",
                      flush=True)
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
