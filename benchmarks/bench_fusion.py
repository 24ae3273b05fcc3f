"""Per-decision cost of a KPR decision against the auxiliary policies' forward passes alone.

A study's own setting (``--env``, default goalgrid): the last knowledge level of `knowledge/<env>.kpr`
(goalgrid "high": 17 auxiliary policies, 12 formulas; the Atari files' "paper" level), each policy the
network its learner builds (goalgrid: the cpu budget's DQN MLP; Atari: PPO's Nature CNN on 4x84x84
frames), the state latent from the VAE the study fits (`MLPVAE`, 16-d; Atari: appendix E's `ConvVAE`,
32-d). A KPR decision is: the aux forwards, their softmax, the VAE embedding, `KPRNet` and the eq. 8 vote;
``kpr no state`` is the same without the VAE (the ablation); ``kpr members`` (beyond the paper) adds the
ensemble's 5 main-task networks as TM's leaf and has no VAE (`runtime.fusion.methods.MeanPolicy`). All paths run in the same process, one
thread, inference mode, interleaved; each figure is the median over repeats of the mean time of a few
calls, divided by the batch size. Target: KPR / aux <= 1.25 (fusion adds at most 25%). Weights are
untrained: the cost does not depend on them. The multiply-accumulates of the aux policies and of the
VAE's embedding are printed too: their sum over the aux policies' alone bounds the ratio from below
whatever the kernels (appendix E's image encoder, 32-64-128-256-512 convolutions, is several Nature CNNs).

Run from the repository root: ``python -m benchmarks.bench_fusion [--env roadrunner] [--repeats N]``.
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
from runtime.study.budgets import BUDGETS
from runtime.envs import ADAPTERS
from runtime.fusion.kpr import KPRNet
from runtime.fusion.vae import ConvVAE, MLPVAE
from runtime.fusion.vote import vote
from runtime.learn.dqn import DQNConfig
from runtime.learn.ppo import PPOConfig
from runtime.fusion.methods import MeanPolicy
from runtime.policy.checkpoint import build_network
from runtime.study.models import MEMBERS_DROPOUT

KNOWLEDGE = Path(__file__).parent.parent / "knowledge"
TARGET_RATIO = 1.25


def time_ms(fn: Callable[[], object], inner: int) -> float:
    start = time.perf_counter()
    for _ in range(inner):
        fn()
    return (time.perf_counter() - start) * 1e3 / inner


def macs(fn: Callable[[], object], modules: list[torch.nn.Module]) -> int:
    """Multiply-accumulates of the convolutions and linear layers inside ``modules`` during one call of
    ``fn`` (per call, whatever the batch: divide by it)."""
    total = [0]

    def count(layer: torch.nn.Module, inputs: tuple[Tensor, ...], out: Tensor) -> None:
        if isinstance(layer, torch.nn.Conv2d):
            total[0] += out.numel() * (layer.in_channels // layer.groups) * layer.kernel_size[0] * layer.kernel_size[1]
        elif isinstance(layer, torch.nn.Linear):
            total[0] += out.numel() * layer.in_features

    hooks = [m.register_forward_hook(count) for module in modules for m in module.modules()
             if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    try:
        fn()
    finally:
        for hook in hooks:
            hook.remove()
    return total[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--env", default="goalgrid", choices=("goalgrid", "roadrunner", "riverraid", "spaceinvaders"))
    parser.add_argument("--batches", default="1,1024", help="comma-separated batch sizes")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)

    program = compile_file(KNOWLEDGE / f"{args.env}.kpr").program
    level = program.rule_sets[program.experiment.levels[-1]]
    adapter = ADAPTERS[args.env](program.env.params)
    obs_shape = adapter.observation_space.shape
    conv = adapter.state_encoder == "conv"
    config = PPOConfig() if adapter.default_learner == "ppo" else DQNConfig.cpu()
    spec = config.network_spec(obs_shape, program.env.n_actions)
    policies = [build_network(spec).eval() for _ in level.tasks]
    latent = 32 if conv else 16  # the latent of the study's budgets (runtime.study.budgets)
    vae = (ConvVAE(obs_shape, latent) if conv else MLPVAE(obs_shape, latent_dim=latent)).eval()
    graphs = [f.graph for f in level.formulas]
    net = KPRNet(program.env.n_actions, [program.main.name, *level.tasks], graphs, latent_dim=latent).eval()
    no_state = KPRNet(program.env.n_actions, [program.main.name, *level.tasks], graphs, latent_dim=None,
                      use_state_node=False).eval()
    with_members = KPRNet(program.env.n_actions, [program.main.name, *level.tasks], graphs, latent_dim=None,
                          use_state_node=False, main_leaf=True, leaf_dropout=MEMBERS_DROPOUT).eval()
    ensemble = MeanPolicy([build_network(spec).eval() for _ in range(BUDGETS["cpu"].ensemble_size)])
    sizes = sorted(g.number_of_nodes() for g in graphs)
    print(f"{args.env} level {level.name}: {len(policies)} aux policies {spec}; {len(graphs)} formulas of "
          f"{sizes[0]}-{sizes[-1]} nodes; {type(vae).__name__} latent {latent}")

    def aux_forward(obs: Tensor) -> list[Tensor]:
        return [policy(obs) for policy in policies]

    def kpr_decision(obs: Tensor) -> Tensor:
        probs = torch.stack(aux_forward(obs), dim=1).softmax(dim=-1)
        return vote(net(probs, vae.embed(obs)).softmax(dim=-1))[1]

    def kpr_no_state(obs: Tensor) -> Tensor:
        probs = torch.stack(aux_forward(obs), dim=1).softmax(dim=-1)
        return vote(no_state(probs, None).softmax(dim=-1))[1]

    def kpr_members(obs: Tensor) -> Tensor:
        probs = torch.stack([ensemble(obs), *aux_forward(obs)], dim=1).softmax(dim=-1)
        return vote(with_members(probs, None).softmax(dim=-1))[1]

    with torch.inference_mode():
        for batch in (int(b) for b in args.batches.split(",")):
            obs = torch.rand(batch, *obs_shape) if conv else (torch.rand(batch, *obs_shape) < 0.1).float()
            probs = torch.stack(aux_forward(obs), dim=1).softmax(dim=-1)
            z = vae.embed(obs)
            logits = net(probs, z)
            paths: dict[str, Callable[[], object]] = {
                "aux": lambda: aux_forward(obs),
                "kpr": lambda: kpr_decision(obs),
                "kpr no state": lambda: kpr_no_state(obs),
                "kpr members": lambda: kpr_members(obs),
                "  vae embed": lambda: vae.embed(obs),
                "  KPRNet": lambda: net(probs, z),
                "  vote": lambda: vote(logits.softmax(dim=-1)),
            }
            if batch == 1:  # the arithmetic floor of the ratio: what the state node adds at best
                aux_macs, vae_macs = macs(lambda: aux_forward(obs), policies), macs(lambda: vae.embed(obs), [vae])
                print(f"multiply-accumulates per decision: aux policies {aux_macs / 1e6:.1f}M "
                      f"({aux_macs / len(policies) / 1e6:.1f}M each), VAE embedding {vae_macs / 1e6:.1f}M: "
                      f"kpr/aux >= {(aux_macs + vae_macs) / aux_macs:.2f} on arithmetic alone")
            inner = 20 if batch == 1 else 1
            for fn in paths.values():  # warm-up
                time_ms(fn, 3 * inner)
            samples: dict[str, list[float]] = {name: [] for name in paths}
            for _ in range(args.repeats):
                for name, fn in paths.items():
                    samples[name].append(time_ms(fn, inner))
            per = {name: statistics.median(ts) / batch for name, ts in samples.items()}
            print(f"batch {batch}: ms per decision")
            for name, ms in per.items():
                print(f"  {name:<12} {ms:.5f}")
            for name in ("kpr", "kpr no state", "kpr members"):
                ratio = per[name] / per["aux"]
                verdict = "meets" if ratio <= TARGET_RATIO else "misses"
                print(f"  ratio {name}/aux = {ratio:.2f} ({verdict} the target <= {TARGET_RATIO})")


if __name__ == "__main__":
    main()
