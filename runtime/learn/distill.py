"""Policy distillation (Rusu et al., 2016), a baseline of the paper's section 4: a student network
trained to match the main policy's softened outputs on the states the main policy visits."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from runtime.policy.checkpoint import build_network


TEMPERATURE: dict[str, float] = {"dqn": 0.01, "ppo": 1.0}
"""The softening that suits each learner's outputs: a DQN teacher's logits are Q-values, sharpened
with Rusu et al.'s tau = 0.01; a PPO teacher's logits are its policy's log-probabilities, so tau = 1
makes the student match the teacher's own action distribution."""


@dataclass(frozen=True)
class DistillConfig:
    temperature: float = 0.01
    """Softening of the teacher's Q-values, ``softmax(q / tau)``; Rusu et al. sharpen DQN teachers with
    tau = 0.01."""
    epochs: int = 30
    batch_size: int = 256
    lr: float = 1e-3
    seed: int = 0


def distill(teacher: nn.Module, spec: dict[str, Any], obs: Tensor, config: DistillConfig,
            unit: Callable[[Tensor], Tensor] = lambda x: x, chunk: int = 1024) -> tuple[nn.Module, dict]:
    """Train a fresh ``build_network(spec)`` on ``obs`` ``(N, *in_shape)`` with the KL divergence

    .. math:: \\mathrm{KL}\\big(\\mathrm{softmax}(q_T(s)/\\tau) \\,\\Vert\\, \\mathrm{softmax}(q_S(s))\\big),

    Adam, mini-batches shuffled by ``config.seed``. ``obs`` may be stored observations (uint8 frames)
    that ``unit`` turns into the networks' float input, a mini-batch (or ``chunk`` states) at a time.
    Returns the student (eval mode) and its final loss and argmax agreement with the teacher on ``obs``.
    """
    generator = torch.Generator().manual_seed(config.seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        student = build_network(spec).to(obs.device)

    def over_chunks(net: nn.Module) -> Tensor:
        return torch.cat([net(unit(obs[i:i + chunk])) for i in range(0, len(obs), chunk)])

    with torch.no_grad():
        teacher_logits = over_chunks(teacher)
        target = F.softmax(teacher_logits / config.temperature, dim=1)
    optimizer = torch.optim.Adam(student.parameters(), lr=config.lr)
    n = obs.shape[0]
    for _ in range(config.epochs):
        for idx in torch.randperm(n, generator=generator).split(config.batch_size):
            idx = idx.to(obs.device)
            loss = F.kl_div(F.log_softmax(student(unit(obs[idx])), dim=1), target[idx], reduction="batchmean")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    student.eval()
    with torch.no_grad():
        out = over_chunks(student)
        loss = F.kl_div(F.log_softmax(out, dim=1), target, reduction="batchmean").item()
        agree = (out.argmax(dim=1) == teacher_logits.argmax(dim=1)).float().mean().item()
    return student, {"loss": loss, "accuracy": agree}
