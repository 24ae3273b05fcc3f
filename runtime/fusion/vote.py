"""The parameter-less fusion of the formula policies by entropy filtering and vote counting (paper eq. 8)."""

from __future__ import annotations

import torch
from torch import Tensor


def entropy(probs: Tensor) -> Tensor:
    """Shannon entropy over the last dim, ``0 log 0 = 0``: ``(*, A)`` -> ``(*)``.

    The probabilities are sorted before summing, so permutations of one distribution get bit-identical
    entropies (and tie exactly in `vote`).
    """
    p = probs.sort(dim=-1).values
    return -torch.special.xlogy(p, p).sum(dim=-1)


def vote(probs: Tensor, k: int = 3) -> tuple[Tensor, Tensor]:
    """Eq. 8: keep the ``k`` most confident formula policies, then count votes.

    1. Filtering: the ``min(k, F)`` formula outputs of lowest entropy (`entropy`) are kept.
    2. Counting: each kept output gives +1 to its top action and -1 to its bottom action; the score of
       action ``j`` is :math:`(o_j^+ - o_j^-)/|\\mathcal{A}|`. (A uniform output's top and bottom are
       both action 0, so its votes cancel.)

    Tie-breaks, all deterministic:

    * equal entropies: the lower formula index is kept;
    * equal probabilities inside one output: its top and its bottom action are the lowest such index;
    * equal best scores: the action with the higher mean probability over the kept outputs wins, and
      among exact ties of that too, the lowest action index.

    Args:
        probs: ``(B, F, A)`` action distributions, one per formula (softmax of `KPRNet`'s logits).
        k: how many formula outputs to keep (3 in the paper).

    Returns:
        scores: ``(B, A)`` float, the eq. 8 values (in ``[-k/|A|, k/|A|]``, not a distribution);
        actions: ``(B,)`` long, the chosen action per state.
    """
    if probs.dim() != 3:
        raise ValueError(f"vote expects probs of shape (B, F, A), got {tuple(probs.shape)}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n_actions = probs.shape[-1]
    keep = min(k, probs.shape[1])
    order = entropy(probs).sort(dim=1, stable=True).indices[:, :keep]  # (B, keep)
    kept = probs.gather(1, order.unsqueeze(-1).expand(-1, -1, n_actions))  # (B, keep, A)
    counts = torch.zeros(probs.shape[0], n_actions, dtype=probs.dtype, device=probs.device)
    ones = torch.ones(kept.shape[:2], dtype=probs.dtype, device=probs.device)
    counts.scatter_add_(1, kept.argmax(dim=-1), ones)  # argmax/argmin return the first extremum
    counts.scatter_add_(1, kept.argmin(dim=-1), -ones)
    best = counts == counts.max(dim=1, keepdim=True).values
    mean_prob = kept.mean(dim=1).masked_fill(~best, -1.0)
    return counts / n_actions, mean_prob.argmax(dim=1)
