"""MLP fusion, the paper's ablation of KPR without the logical graphs (section 4, appendix E)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


class MLPFusion(nn.Module):
    """An MLP on the concatenated auxiliary action distributions (optionally with the VAE latent):
    the GNN of `KPRNet` replaced by ``Linear -> ReLU`` per hidden width, then a linear map to logits.
    Trained with plain cross-entropy against the main policy's argmax action.

    Args:
        n_aux: number of auxiliary policies.
        n_actions: ``|A|``.
        hidden: hidden widths (appendix E: two layers of 64).
        latent_dim: width of ``z_s`` to append to the input, or None to use the distributions only.
        seed: seeds the initialisation (the global RNG is untouched).

    Shapes:
        aux_probs: ``(B, n_aux, |A|)``; z: ``(B, latent_dim)`` (only with ``latent_dim``);
        output: ``(B, |A|)`` logits.
    """

    def __init__(self, n_aux: int, n_actions: int, hidden: Sequence[int] = (64, 64), latent_dim: int | None = None, seed: int = 0) -> None:
        super().__init__()
        self.n_aux = n_aux
        self.n_actions = n_actions
        self.latent_dim = latent_dim
        widths = [n_aux * n_actions + (latent_dim or 0), *hidden]
        layers: list[nn.Module] = []
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for w_in, w_out in zip(widths[:-1], widths[1:]):
                layers += [nn.Linear(w_in, w_out), nn.ReLU()]
            layers.append(nn.Linear(widths[-1], n_actions))
        self.mlp = nn.Sequential(*layers)

    def reset_parameters(self) -> None:
        for layer in self.mlp:
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()

    def forward(self, aux_probs: Tensor, z: Tensor | None = None) -> Tensor:
        if aux_probs.dim() != 3 or aux_probs.shape[1:] != (self.n_aux, self.n_actions):
            raise ValueError(f"aux_probs must be (B, {self.n_aux}, {self.n_actions}), got {tuple(aux_probs.shape)}")
        x = aux_probs.flatten(1)
        if self.latent_dim is not None:
            if z is None or z.shape != (aux_probs.shape[0], self.latent_dim):
                raise ValueError(f"this MLPFusion takes z of shape ({aux_probs.shape[0]}, {self.latent_dim})")
            x = torch.cat([x, z], dim=1)
        return self.mlp(x)
