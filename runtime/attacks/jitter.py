"""The Jitter attack (Schwinn et al., 2021), paper appendix D.3, eq. 11."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.nn import functional as F

from runtime.attacks.fgsm import check_eps


class Jitter:
    """PGD-style L-inf steps on the Jitter loss (eq. 11), ascended:

    .. math::
        \\hat z = \\mathrm{softmax}\\Big(\\alpha_s \\frac{z}{\\lVert z\\rVert_\\infty}\\Big), \\quad
        L = \\frac{1}{|\\mathcal A|}\\lVert \\hat z + \\mathcal N(0, \\sigma^2) - \\mathrm{onehot}(y)\\rVert_2^2
        \\ \\big/\\ \\lVert x' - x\\rVert_\\infty \\text{ once } x' \\text{ is misclassified},

    so the logit scale does not matter (the normalised, scaled softmax), the noise diversifies the
    target class, and a sample already fooled is pushed less, favouring small perturbations. Each
    step: ``x' <- Proj(x' + alpha * sign(grad L))`` in the eps ball and ``[0, 1]``. The last iterate
    is returned, as in the authors' method: a sample fooled mid-way can be pulled back across the
    boundary by the norm term.

    Args:
        eps: L-inf radius in ``[0, 1]``.
        alpha: step size (default ``eps / 4``); steps: iterations (default 10).
        scale: ``alpha_s`` of eq. 11 (default 10); std: ``sigma`` of the noise (default 0.1).
        random_start: start from a uniform point of the ball.
        generator: the attack's own `torch.Generator` (start and noise).
    """

    def __init__(self, eps: float, alpha: float | None = None, steps: int = 10, scale: float = 10.0,
                 std: float = 0.1, random_start: bool = True, generator: torch.Generator | None = None) -> None:
        self.eps = check_eps("Jitter", eps)
        self.alpha = self.eps / 4 if alpha is None else float(alpha)
        if steps < 1:
            raise ValueError(f"Jitter steps must be >= 1, got {steps}")
        self.steps, self.scale, self.std, self.random_start = steps, scale, std, random_start
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)

    def _randn(self, like: Tensor) -> Tensor:
        return torch.randn(like.shape, generator=self.generator, dtype=like.dtype).to(like.device)

    def __call__(self, model: Callable[[Tensor], Tensor], obs: Tensor, labels: Tensor | None = None) -> Tensor:
        x0 = obs.detach()
        if labels is None:
            with torch.no_grad():
                labels = model(x0).argmax(dim=1)
        x = x0.clone()
        if self.random_start:
            noise = torch.rand(x0.shape, generator=self.generator, dtype=x0.dtype).to(x0.device)
            x = (x0 + (2 * noise - 1) * self.eps).clamp_(0.0, 1.0)
        target: Tensor | None = None
        for _ in range(self.steps):
            x.requires_grad_(True)
            with torch.enable_grad():
                z = model(x)
                if target is None:
                    target = F.one_hot(labels, z.shape[1]).to(x0.dtype)
                z_hat = F.softmax(self.scale * z / z.abs().amax(dim=1, keepdim=True).clamp_min(1e-12), dim=1)
                if self.std:
                    z_hat = z_hat + self.std * self._randn(z_hat)
                loss = ((z_hat - target) ** 2).mean(dim=1)  # (B,)
                fooled = z.argmax(dim=1) != labels
                norm = (x - x0).flatten(1).abs().amax(dim=1)
                divide = fooled & (norm > 0)
                loss = torch.where(divide, loss / norm.clamp_min(1e-12), loss)
                (grad,) = torch.autograd.grad(loss.sum(), x)
            x = x.detach() + self.alpha * grad.sign()
            x = torch.min(torch.max(x, x0 - self.eps), x0 + self.eps).clamp_(0.0, 1.0)
        return x.detach()

    def __repr__(self) -> str:
        return f"Jitter(eps={self.eps}, alpha={self.alpha}, steps={self.steps}, scale={self.scale}, std={self.std})"
