"""Per-decision cost of a KPR decision against the auxiliary policies' forward passes alone.

The gridworld study's own setting: the "high" knowledge level of `knowledge/goalgrid.kpr` (17 auxiliary
policies, 12 formulas), each policy the network `train_dqn` builds at the cpu budget, a 16-d state
latent from an `MLPVAE`. A KPR decision is: the 17 aux forwards, their softmax, the VAE embedding,
`KPRNet` and the eq. 8 vote. Both paths run in the same process, one thread, inference mode,
interleaved; each figure is the median over repeats of the mean time of a few calls, divided by the
batch size. Target: KPR / aux <= 1.25 (fusion adds at most 25%). Weights are untrained: the cost
does not depend on them.

Run from the repository root: ``python -m benchmarks.bench_fusion [--repeats N]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor

from kprlang import compile_file
from runtime.fusion.kpr import KPRNet
from runtime.fusion.vae import MLPVAE
from runtime.fusion.vote import vote
from runtime.learn.dqn import DQNConfig
from runtime.policies import build_network

KPR_FILE = Path(__file__).parent.parent / "knowledge" / "goalgrid.kpr"
LATENT = 16
TARGET_RATIO = 1.25


def time_ms(fn: Callable[[], object], inner: int) -> float:
    start = time.perf_counter()
    for _ in range(inner):
        fn()
    return (time.perf_counter() - start) * 1e3 / inner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)

    program = compile_file(KPR_FILE).program
    high = program.rule_sets["high"]
    size = program.env.params["size"]
    obs_shape = (13, size, size)
    spec = DQNConfig.cpu().network_spec(obs_shape, program.env.n_actions)
    policies = [build_network(spec).eval() for _ in high.tasks]
    vae = MLPVAE(obs_shape, latent_dim=LATENT).eval()
    graphs = [f.graph for f in high.formulas]
    net = KPRNet(program.env.n_actions, [program.main.name, *high.tasks], graphs, latent_dim=LATENT).eval()
    sizes = sorted(g.number_of_nodes() for g in graphs)
    print(f"{len(policies)} aux policies {spec}; {len(graphs)} formulas of {sizes[0]}-{sizes[-1]} nodes; latent {LATENT}")

    def aux_forward(obs: Tensor) -> list[Tensor]:
        return [policy(obs) for policy in policies]

    def kpr_decision(obs: Tensor) -> Tensor:
        probs = torch.stack(aux_forward(obs), dim=1).softmax(dim=-1)
        return vote(net(probs, vae.embed(obs)).softmax(dim=-1))[1]

    with torch.inference_mode():
        for batch in (1, 1024):
            obs = (torch.rand(batch, *obs_shape) < 0.1).float()
            probs = torch.stack(aux_forward(obs), dim=1).softmax(dim=-1)
            z = vae.embed(obs)
            logits = net(probs, z)
            paths: dict[str, Callable[[], object]] = {
                "aux": lambda: aux_forward(obs),
                "kpr": lambda: kpr_decision(obs),
                "  vae embed": lambda: vae.embed(obs),
                "  KPRNet": lambda: net(probs, z),
                "  vote": lambda: vote(logits.softmax(dim=-1)),
            }
            inner = 20 if batch == 1 else 1
            for fn in paths.values():  # warm-up
                time_ms(fn, 3 * inner)
            samples: dict[str, list[float]] = {name: [] for name in paths}
            for _ in range(args.repeats):
                for name, fn in paths.items():
                    samples[name].append(time_ms(fn, inner))
            per = {name: statistics.median(ts) / batch for name, ts in samples.items()}
            ratio = per["kpr"] / per["aux"]
            verdict = "meets" if ratio <= TARGET_RATIO else "misses"
            print(f"batch {batch}: ms per decision")
            for name, ms in per.items():
                print(f"  {name:<12} {ms:.5f}")
            print(f"  ratio kpr/aux = {ratio:.2f} ({verdict} the target <= {TARGET_RATIO})")


if __name__ == "__main__":
    main()
