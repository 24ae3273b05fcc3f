"""The Square attack (Andriushchenko et al., 2020), L-inf, paper appendix D.4, eq. 12: a black-box
random search that needs only the victim's outputs (no gradients)."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from runtime.attacks.fgsm import check_eps


def margin(logits: Tensor, labels: Tensor) -> Tensor:
    """Eq. 12's loss ``f_y(x) - max_{k != y} f_k(x)`` per sample, ``(B,)``; below 0 means fooled."""
    true = logits.gather(1, labels[:, None]).squeeze(1)
    other = logits.scatter(1, labels[:, None], float("-inf")).amax(dim=1)
    return true - other


class Square:
    """Random search over square-shaped L-inf updates at the boundary of the eps ball.

    Start: vertical stripes, ``x + eps * s`` with one random sign ``s`` per (channel, column). Then for
    ``n_queries`` iterations: a square of side ``round(sqrt(p * H * W))`` at a random position gets a
    new random sign per channel (``+-eps`` around ``x``), and the candidate is kept only for the
    samples whose margin (eq. 12) it lowers; fooled samples stop changing and are no longer queried
    (each iteration queries the victim on the samples still standing only). ``p`` follows the paper's
    schedule, halving at fixed fractions of the budget from ``p_init``.

    Inputs are ``(B, C, H, W)`` images (a flat ``(B, D)`` input is treated as ``(B, 1, 1, D)``).

    Args:
        eps: L-inf radius in ``[0, 1]``.
        n_queries: iterations (one victim query per iteration for the batch).
        p_init: initial fraction of the pixels a square covers.
        generator: the attack's own `torch.Generator`.
    """

    def __init__(self, eps: float, n_queries: int = 100, p_init: float = 0.8,
                 generator: torch.Generator | None = None) -> None:
        self.eps = check_eps("Square", eps)
        if n_queries < 1:
            raise ValueError(f"Square n_queries must be >= 1, got {n_queries}")
        self.n_queries, self.p_init = n_queries, p_init
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)

    def p_at(self, i: int) -> float:
        """The square-size fraction at iteration ``i``: the paper's schedule, rescaled from a
        10 000-query budget to ``n_queries``."""
        it = int(i / self.n_queries * 10_000)
        halvings = sum(it > b for b in (10, 50, 200, 500, 1000, 2000, 4000, 6000, 8000))
        return self.p_init / 2**halvings

    def _signs(self, shape: tuple[int, ...], device) -> Tensor:
        return (torch.randint(0, 2, shape, generator=self.generator, device=self.generator.device) * 2 - 1).to(device)

    @torch.no_grad()
    def __call__(self, model: Callable[[Tensor], Tensor], obs: Tensor, labels: Tensor | None = None) -> Tensor:
        x0 = obs.detach()
        images = x0 if x0.dim() == 4 else x0.reshape(x0.shape[0], 1, 1, -1)
        b, c, h, w = images.shape
        if labels is None:
            labels = model(x0).argmax(dim=1)
        stripes = self._signs((b, c, 1, w), x0.device).to(x0.dtype).expand(b, c, h, w)
        best = (images + self.eps * stripes).clamp(0.0, 1.0)
        best_margin = margin(model(best.reshape(x0.shape)), labels)
        for i in range(self.n_queries):
            active = best_margin > 0
            if not active.any():
                break
            side = max(1, min(h, w, round(math.sqrt(self.p_at(i) * h * w))))
            r = int(torch.randint(0, h - side + 1, (1,), generator=self.generator, device=self.generator.device))
            col = int(torch.randint(0, w - side + 1, (1,), generator=self.generator, device=self.generator.device))
            signs = self._signs((b, c, 1, 1), x0.device).to(x0.dtype)  # drawn for the whole batch: the
            if bool(active.all()):                                    # stream does not depend on who is left
                # Every sample still standing (the common case against a robust victim): the same
                # candidates and margins without gathering and scattering the whole batch.
                candidate = best.clone()
                candidate[:, :, r:r + side, col:col + side] = (
                    images[:, :, r:r + side, col:col + side] + self.eps * signs).clamp(0.0, 1.0)
                cand_margin = margin(model(candidate.reshape(x0.shape)), labels)
                better = cand_margin < best_margin
                best = torch.where(better[:, None, None, None], candidate, best)
                best_margin = torch.where(better, cand_margin, best_margin)
                continue
            idx = active.nonzero().squeeze(1)
            candidate = best[idx]  # advanced indexing: already a copy
            candidate[:, :, r:r + side, col:col + side] = (
                images[idx, :, r:r + side, col:col + side] + self.eps * signs[idx]).clamp(0.0, 1.0)
            cand_margin = margin(model(candidate.reshape(len(idx), *x0.shape[1:])), labels[idx])
            better = cand_margin < best_margin[idx]
            best[idx[better]] = candidate[better]
            best_margin[idx[better]] = cand_margin[better]
        return best.reshape(x0.shape)

    def __repr__(self) -> str:
        return f"Square(eps={self.eps}, n_queries={self.n_queries}, p_init={self.p_init})"
