"""Attacked decisions per second for each attack on a batch of 256 Atari-size observations (4x84x84)
against the Nature CNN, and the ratio to a plain forward pass, measured in one run.

    python -m benchmarks.bench_attacks [--batch 256] [--repeats 3] [--threads N]

Attacks at their `kprc run` defaults (`runtime.attacks.ATTACKS`): FGSM 1 gradient, PGD and Jitter
10 gradients, Square 100 queries. Each figure is the median of the repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from runtime.attacks import ATTACKS, AttackSettings
from runtime.policy.checkpoint import build_network


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--eps", type=float, default=0.002)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = build_network({"arch": "nature_cnn", "in_shape": [4, 84, 84], "n_actions": 18}).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    obs = torch.rand(args.batch, 4, 84, 84)

    def timed(fn) -> float:
        fn()  # warm-up
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    with torch.no_grad():
        forward = timed(lambda: net(obs).argmax(dim=1))
    print(f"Nature CNN, batch {args.batch} x 4x84x84, {args.threads} threads, eps {args.eps}")
    print(f"  plain forward: {args.batch / forward:9.1f} decisions/s")
    for name, make in ATTACKS.items():
        attack = make(args.eps, torch.Generator().manual_seed(0), AttackSettings())
        t = timed(lambda: net(attack(net, obs)).argmax(dim=1))
        print(f"  {name:<7} {args.batch / t:9.1f} attacked decisions/s   cost x{t / forward:7.1f} of a forward")


if __name__ == "__main__":
    main()
