"""Supervised training of a fusion model (`KPRNet` with eq. 7, `MLPFusion` with cross-entropy)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class FusionConfig:
    epochs: int = 20
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.0
    seed: int = 0
    """Seeds the mini-batch shuffling (the model's initialisation has its own seed)."""


@dataclass(frozen=True)
class FusionFitResult:
    loss: float
    """The loss over the whole training set after the last epoch."""
    accuracy: float
    """The fraction of argmax predictions equal to the target, over the training set after the last
    epoch; with per-formula logits ``(B, F, A)``, over every (state, formula) pair (not the vote)."""


def fit_fusion(
    model: nn.Module,
    aux_probs: Tensor,
    z: Tensor | None,
    targets: Tensor,
    config: FusionConfig,
    loss_fn: Callable[[Tensor, Tensor], Tensor],
    progress: Callable[[int, float], None] | None = None,
) -> FusionFitResult:
    """Mini-batch Adam on ``loss_fn(model(aux_probs, z), targets)``.

    Args:
        model: maps ``(aux_probs (b, n_aux, A), z (b, latent) or None)`` to logits ``(b, F, A)`` or ``(b, A)``.
        aux_probs: ``(B, n_aux, A)`` the auxiliary policies' distributions on the training states.
        z: ``(B, latent)`` the (frozen) VAE latents of the same states, or None.
        targets: ``(B,)`` long, the main policy's argmax action per state.
        config: epochs, batch size, learning rate, weight decay, shuffling seed.
        loss_fn: e.g. `runtime.fusion.kpr.fusion_loss` or `torch.nn.functional.cross_entropy`.
        progress: called after every epoch with ``(epoch, mean training loss of that epoch)``.

    The inputs are detached (the policies and the VAE are not trained here). The model is put in
    training mode for the loop and its previous mode is restored afterwards.
    """
    n = targets.shape[0]
    if n == 0:
        raise ValueError("fit_fusion needs at least one training state")
    if aux_probs.shape[0] != n or (z is not None and z.shape[0] != n):
        raise ValueError("aux_probs, z and targets must have the same number of states")
    aux_probs = aux_probs.detach()
    z = z.detach() if z is not None else None
    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    was_training = model.training
    model.train()
    for epoch in range(config.epochs):
        total = 0.0
        for idx in torch.randperm(n, generator=generator).split(config.batch_size):
            idx = idx.to(aux_probs.device)
            loss = loss_fn(model(aux_probs[idx], z[idx] if z is not None else None), targets[idx])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += loss.item() * idx.numel()
        if progress is not None:
            progress(epoch, total / n)
    model.eval()
    with torch.no_grad():
        loss_sum, correct, count = 0.0, 0, 0
        for idx in torch.arange(n, device=aux_probs.device).split(config.batch_size):
            logits = model(aux_probs[idx], z[idx] if z is not None else None)
            target = targets[idx].view(-1, *([1] * (logits.dim() - 2)))
            loss_sum += loss_fn(logits, targets[idx]).item() * idx.numel()
            hits = logits.argmax(dim=-1) == target
            correct += int(hits.sum())
            count += hits.numel()
    model.train(was_training)
    return FusionFitResult(loss=loss_sum / n, accuracy=correct / count)
