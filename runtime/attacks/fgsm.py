"""The Fast Gradient Sign Method (Goodfellow et al., 2015), paper appendix D.1, eq. 9."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.nn import functional as F


def check_eps(attack: str, eps: float) -> float:
    """``eps`` as a float, or a ValueError naming the attack and the value when it is outside [0, 1]."""
    if not 0.0 <= eps <= 1.0:
        raise ValueError(f"{attack} eps must be in [0, 1], got {eps!r}")
    return float(eps)


class FGSM:
    """One signed-gradient step of size ``eps`` in the L-inf ball, pixels kept in ``[0, 1]``:

    .. math::
        x' = \\mathrm{clip}_{[0, 1]}\\big(x + \\epsilon \\cdot \\mathrm{sign}(\\nabla_x J(\\theta, x, y))\\big)
        \\quad \\text{(eq. 9)},

    with ``J`` the cross-entropy of the victim's logits against ``y``. By default ``y`` is the victim's
    own clean argmax action (the attacker wants it to do anything else).

    The gradient is taken with `torch.autograd.grad` w.r.t. the input only, so the model's parameters
    get no ``.grad`` and its train/eval mode is left as it is; no random numbers are drawn. Gradients
    are switched on for the call (it works inside ``torch.no_grad``, not inside ``torch.inference_mode``).

    Args:
        eps: the L-inf radius, in ``[0, 1]``.
    """

    def __init__(self, eps: float) -> None:
        self.eps = check_eps("FGSM", eps)

    def __call__(self, model: Callable[[Tensor], Tensor], obs: Tensor, labels: Tensor | None = None) -> Tensor:
        """Perturb a batch.

        Args:
            model: maps observations ``(B, ...)`` to logits ``(B, A)``; must be differentiable in them.
            obs: ``(B, ...)`` float observations in ``[0, 1]``.
            labels: ``(B,)`` long target actions, or None for the model's argmax on ``obs``.

        Returns:
            ``(B, ...)`` the adversarial observations, detached, ``|x' - x|_inf <= eps``, in ``[0, 1]``.
        """
        x = obs.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            logits = model(x)
            if logits.dim() != 2 or logits.shape[0] != obs.shape[0]:
                raise ValueError(f"FGSM needs a model returning logits (B, A), got shape {tuple(logits.shape)}")
            if labels is None:
                labels = logits.argmax(dim=1)
            # A sum, not a mean: each state's gradient does not shrink with the batch size.
            loss = F.cross_entropy(logits, labels.detach(), reduction="sum")
            (grad,) = torch.autograd.grad(loss, x)
        return (obs.detach() + self.eps * grad.sign()).clamp_(0.0, 1.0)

    def __repr__(self) -> str:
        return f"FGSM(eps={self.eps})"
