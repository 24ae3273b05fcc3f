"""Per-decision cost of a KPR decision against the auxiliary policies' forward passes alone.

Gridworld setting (paper appendix A, "high" knowledge level): 17 auxiliary MLP policies (13x7x7
observations flattened, hidden 128-128, 4 actions), 12 formulas of 4-9 nodes (state node included),
a 16-d state latent from an `MLPVAE`. A KPR decision is: the 17 aux forwards, their softmax, the VAE
embedding, `KPRNet` and the eq. 8 vote. Both paths run in the same process, one thread, inference
mode, interleaved; each figure is the median over repeats of the mean time of a few calls, divided by
the batch size. Target: KPR / aux <= 1.25 (fusion adds at most 25%).

Run from the repository root: ``python -m benchmarks.bench_fusion [--repeats N]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import networkx as nx
import torch
from torch import Tensor, nn

from runtime.fusion.kpr import KPRNet
from runtime.fusion.vae import MLPVAE
from runtime.fusion.vote import vote

OBS_SHAPE = (13, 7, 7)
N_ACTIONS = 4
N_AUX = 17
LATENT = 16
TARGET_RATIO = 1.25

Tree = str | tuple["str", ...]

# Twelve formulas over T1..T17 (appendix A.1's, resized to span 4..9 nodes with the state node).
FORMULAS: tuple[Tree, ...] = (
    ("implies", "TM", "T1"),
    ("implies", "TM", ("not", "T17")),
    ("implies", "TM", ("and", "T1", "T5")),
    ("implies", "TM", ("and", "T1", "T6")),
    ("implies", "TM", ("and", "T1", "T7")),
    ("implies", "TM", ("and", "T2", "T5")),
    ("implies", "TM", ("and", "T3", "T5")),
    ("implies", "TM", ("or", "T11", "T12", "T13")),
    ("implies", "TM", ("or", "T14", "T15", "T16")),
    ("implies", "TM", ("and", ("not", "T9"), ("not", "T10"))),
    ("implies", "TM", ("and", ("or", "T2", "T3"), ("not", "T10"))),
    ("implies", "TM", ("and", "T4", "T8", ("not", "T9"))),
)


def formula_graph(tree: Tree) -> nx.Graph:
    """A formula tree as a `kprlang.ir` graph: operators linked to operands, then the state node."""
    graph = nx.Graph()

    def add(node: Tree) -> int:
        v = graph.number_of_nodes()
        if isinstance(node, str):
            graph.add_node(v, kind="task", name=node)
            return v
        graph.add_node(v, kind="op", name=node[0])
        for child in node[1:]:
            graph.add_edge(v, add(child))
        return v

    add(tree)
    state = graph.number_of_nodes()
    graph.add_node(state, kind="state", name="state")
    graph.add_edges_from((state, v) for v in range(state))
    return graph


def aux_policy() -> nn.Module:
    width = OBS_SHAPE[0] * OBS_SHAPE[1] * OBS_SHAPE[2]
    return nn.Sequential(nn.Flatten(), nn.Linear(width, 128), nn.ReLU(), nn.Linear(128, 128), nn.ReLU(), nn.Linear(128, N_ACTIONS))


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

    policies = [aux_policy().eval() for _ in range(N_AUX)]
    vae = MLPVAE(OBS_SHAPE, latent_dim=LATENT).eval()
    graphs = [formula_graph(tree) for tree in FORMULAS]
    task_names = ["TM", *(f"T{i}" for i in range(1, N_AUX + 1))]
    net = KPRNet(N_ACTIONS, task_names, graphs, latent_dim=LATENT).eval()
    sizes = sorted(g.number_of_nodes() for g in graphs)
    print(f"{N_AUX} aux MLPs {OBS_SHAPE} -> 128 -> 128 -> {N_ACTIONS}; {len(graphs)} formulas of {sizes[0]}-{sizes[-1]} nodes; latent {LATENT}")

    def aux_forward(obs: Tensor) -> list[Tensor]:
        return [policy(obs) for policy in policies]

    def kpr_decision(obs: Tensor) -> Tensor:
        probs = torch.stack(aux_forward(obs), dim=1).softmax(dim=-1)
        return vote(net(probs, vae.embed(obs)).softmax(dim=-1))[1]

    with torch.inference_mode():
        for batch in (1, 1024):
            obs = (torch.rand(batch, *OBS_SHAPE) < 0.1).float()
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
