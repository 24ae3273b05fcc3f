"""The Jitter attack (Schwinn et al., 2021), paper appendix D.3, eq. 11."""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

from runtime.attacks.pgd import PGD


class Jitter(PGD):
    """PGD's L-inf steps (`PGD`) on the Jitter loss (eq. 11), ascended:

    .. math::
        \\hat z = \\mathrm{softmax}\\Big(\\alpha_s \\frac{z}{\\lVert z\\rVert_\\infty}\\Big), \\quad
        L = \\frac{1}{|\\mathcal A|}\\lVert \\hat z + \\mathcal N(0, \\sigma^2) - \\mathrm{onehot}(y)\\rVert_2^2
        \\ \\big/\\ \\lVert x' - x\\rVert_\\infty \\text{ once } x' \\text{ is misclassified},

    so the logit scale does not matter (the normalised, scaled softmax), the noise diversifies the
    target class, and a sample already fooled is pushed less, favouring small perturbations. The last
    iterate is returned, as in the authors' method: a sample fooled mid-way can be pulled back across
    the boundary by the norm term.

    Args:
        eps, alpha, steps, random_start, generator: as for `PGD` (the generator also draws the noise).
        scale: ``alpha_s`` of eq. 11 (default 10); std: ``sigma`` of the noise (default 0.1).
    """

    name = "Jitter"

    def __init__(self, eps: float, alpha: float | None = None, steps: int = 10, scale: float = 10.0,
                 std: float = 0.1, random_start: bool = True, generator: torch.Generator | None = None) -> None:
        super().__init__(eps, alpha, steps, random_start, generator)
        self.scale, self.std = scale, std

    def loss(self, logits: Tensor, labels: Tensor, x: Tensor, x0: Tensor) -> Tensor:
        z_hat = F.softmax(self.scale * logits / logits.abs().amax(dim=1, keepdim=True).clamp_min(1e-12), dim=1)
        if self.std:
            noise = self.random(tuple(z_hat.shape), z_hat.dtype, z_hat.device, normal=True)
            z_hat = z_hat + self.std * noise
        loss = ((z_hat - F.one_hot(labels, logits.shape[1]).to(z_hat.dtype)) ** 2).mean(dim=1)
        norm = (x - x0).flatten(1).abs().amax(dim=1)
        divide = (logits.argmax(dim=1) != labels) & (norm > 0)
        return torch.where(divide, loss / norm.clamp_min(1e-12), loss)

    def __repr__(self) -> str:
        return f"Jitter(eps={self.eps}, alpha={self.alpha}, steps={self.steps}, scale={self.scale}, std={self.std})"
