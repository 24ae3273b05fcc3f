"""FGSM (eq. 9): the ball, the box, the direction of the step, and no side effects on the victim."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from runtime.attacks import FGSM


def identity_victim() -> nn.Linear:
    """logits = x: the action is the larger coordinate. For CE with label y the gradient w.r.t. x is
    softmax(x) - one_hot(y), whose sign is -1 on y and +1 elsewhere."""
    model = nn.Linear(2, 2, bias=False)
    with torch.no_grad():
        model.weight.copy_(torch.eye(2))
    return model


def test_fgsm_step_by_hand() -> None:
    model = identity_victim()
    obs = torch.tensor([[0.6, 0.4], [0.9, 0.1], [0.05, 0.0], [0.2, 0.3]])
    adv = FGSM(0.15)(model, obs)
    # Clean actions 0, 0, 0, 1; each step moves eps away from the clean action, clipped to [0, 1].
    expected = torch.tensor([[0.45, 0.55], [0.75, 0.25], [0.0, 0.15], [0.35, 0.15]])
    torch.testing.assert_close(adv, expected)
    # Flipped: rows 0 (0.45 < 0.55), 2 (0 < 0.15) and 3 (0.35 > 0.15); row 1 keeps action 0.
    assert model(obs).argmax(1).tolist() == [0, 0, 0, 1]
    assert model(adv).argmax(1).tolist() == [1, 0, 1, 0]


def test_fgsm_with_given_labels() -> None:
    model = identity_victim()
    obs = torch.tensor([[0.6, 0.4]])
    adv = FGSM(0.15)(model, obs, labels=torch.tensor([1]))  # push away from action 1
    torch.testing.assert_close(adv, torch.tensor([[0.75, 0.25]]))


def test_fgsm_stays_in_ball_and_box() -> None:
    g = torch.Generator().manual_seed(0)
    model = nn.Sequential(nn.Flatten(), nn.Linear(3 * 5 * 5, 16), nn.ReLU(), nn.Linear(16, 4))
    obs = torch.rand(8, 3, 5, 5, generator=g)
    obs[0] = 0.0
    obs[1] = 1.0
    for eps in (0.0, 0.01, 0.3, 1.0):
        adv = FGSM(eps)(model, obs)
        assert adv.shape == obs.shape and not adv.requires_grad
        assert (adv - obs).abs().max().item() <= eps + 1e-6
        assert adv.min().item() >= 0.0 and adv.max().item() <= 1.0


def test_fgsm_leaves_the_model_alone() -> None:
    model = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 3))
    obs = torch.rand(5, 4)
    rng = torch.get_rng_state()
    for training in (True, False):
        model.train(training)
        FGSM(0.1)(model, obs)
        assert model.training is training
        assert all(p.grad is None for p in model.parameters())
    assert torch.equal(torch.get_rng_state(), rng)
    with torch.no_grad():  # works inside a no_grad caller too
        FGSM(0.1)(model, obs)


def test_fgsm_rejects_bad_eps() -> None:
    for eps in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="eps"):
            FGSM(eps)
    with pytest.raises(ValueError, match="1.5"):
        FGSM(1.5)
