"""Projected Gradient Descent (Madry et al., 2018), paper appendix D.2, eq. 10."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.nn import functional as F

from runtime.attacks.fgsm import check_eps


class PGD:
    """``steps`` signed-gradient steps of size ``alpha`` from a random start in the eps ball:

    .. math::
        x'_0 = \\mathrm{clip}_{[0,1]}(x + u),\\ u \\sim U[-\\epsilon, \\epsilon]^d; \\quad
        x'_{t+1} = \\mathrm{Proj}\\big(x'_t + \\alpha \\cdot \\mathrm{sign}(\\nabla_x J(\\theta, x'_t, y))\\big)
        \\quad \\text{(eq. 10)},

    ``Proj`` clips to the L-inf ball of radius ``eps`` around ``x`` and to ``[0, 1]``; ``J`` is the
    cross-entropy against ``y``, by default the victim's clean argmax action. With ``restarts`` > 1 the
    steps run again from new random starts, and each sample keeps the first result that changes the
    victim's action, else the one of highest ``J``: the first start is the one-start attack's, so a
    sample it fools stays fooled.

    Args:
        eps: L-inf radius in ``[0, 1]``.
        alpha: step size (default ``eps / 4``).
        steps: iterations (default 10).
        random_start: start from a uniform point of the ball (Madry et al.) or from ``x``.
        restarts: random starts (default 1).
        generator: the random start's own `torch.Generator` (the global RNG is not used).
    """

    name = "PGD"

    def __init__(self, eps: float, alpha: float | None = None, steps: int = 10, random_start: bool = True,
                 generator: torch.Generator | None = None, restarts: int = 1) -> None:
        self.eps = check_eps(self.name, eps)
        self.alpha = self.eps / 4 if alpha is None else float(alpha)
        if steps < 1:
            raise ValueError(f"{self.name} steps must be >= 1, got {steps}")
        self.steps = steps
        if restarts < 1 or (restarts > 1 and not random_start):
            raise ValueError(f"{self.name} restarts must be >= 1, and 1 without a random start; got {restarts}")
        self.restarts = restarts
        self.random_start = random_start
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.parts: tuple[tuple[torch.Generator, int], ...] | None = None
        """Set by `runtime.attacks.joined`: the batch is several cells' rows, (generator, rows) each."""

    def random(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device, normal: bool = False) -> Tensor:
        """Uniform [0, 1) (or standard normal) draws of ``shape`` (B, ...) on ``device``: from the attack's
        generator; for a batch joined from several cells (`runtime.attacks.joined`), each cell's rows from
        that cell's own generator, the very draws the cell makes when attacked alone."""
        draw = torch.randn if normal else torch.rand
        parts = self.parts if self.parts is not None else ((self.generator, shape[0]),)
        return torch.cat([draw((n, *shape[1:]), generator=g, dtype=dtype, device=g.device) for g, n in parts]).to(device)

    def loss(self, logits: Tensor, labels: Tensor, x: Tensor, x0: Tensor) -> Tensor:
        """The per-sample objective ascended, ``(B,)``: PGD's is the cross-entropy against ``labels``."""
        return F.cross_entropy(logits, labels, reduction="none")

    def __call__(self, model: Callable[[Tensor], Tensor], obs: Tensor, labels: Tensor | None = None) -> Tensor:
        """``obs`` ``(B, ...)`` in [0, 1] -> adversarial ``(B, ...)``, detached, within the ball."""
        x0 = obs.detach()
        if labels is None:
            with torch.no_grad():
                labels = model(x0).argmax(dim=1)
        best = self._start(model, x0, labels)
        if self.restarts == 1:
            return best
        with torch.no_grad():
            logits = model(best)
            loss, fooled = self.loss(logits, labels, best, x0), logits.argmax(dim=1) != labels
        for _ in range(self.restarts - 1):
            x = self._start(model, x0, labels)
            with torch.no_grad():
                logits = model(x)
                x_loss, x_fooled = self.loss(logits, labels, x, x0), logits.argmax(dim=1) != labels
            better = (x_fooled & ~fooled) | ((x_fooled == fooled) & ~fooled & (x_loss > loss))
            keep = better.view(-1, *([1] * (x0.dim() - 1)))
            best = torch.where(keep, x, best)
            loss, fooled = torch.where(better, x_loss, loss), fooled | x_fooled
        return best

    def _start(self, model: Callable[[Tensor], Tensor], x0: Tensor, labels: Tensor) -> Tensor:
        """One run of the steps from a random start (or from ``x0``)."""
        x = x0.clone()
        if self.random_start:
            noise = self.random(tuple(x0.shape), x0.dtype, x0.device)
            x = (x0 + (2 * noise - 1) * self.eps).clamp_(0.0, 1.0)
        for _ in range(self.steps):
            x.requires_grad_(True)
            with torch.enable_grad():
                (grad,) = torch.autograd.grad(self.loss(model(x), labels, x, x0).sum(), x)
            x = x.detach() + self.alpha * grad.sign()
            x = torch.min(torch.max(x, x0 - self.eps), x0 + self.eps).clamp_(0.0, 1.0)
        return x.detach()

    def __repr__(self) -> str:
        return (f"PGD(eps={self.eps}, alpha={self.alpha}, steps={self.steps}, random_start={self.random_start}, "
                f"restarts={self.restarts})")
