"""The four attacks: the L-inf ball and [0, 1] are respected, a linear model is flipped exactly where
the ball allows it, and every random draw comes from the attack's own generator."""

import pytest
import torch
from torch import nn

from runtime.attacks import FGSM, PGD, Jitter, Square

EPS = 0.05


def _attacks(eps: float = EPS, seed: int = 0):
    g = lambda: torch.Generator().manual_seed(seed)  # noqa: E731
    return {
        "fgsm": FGSM(eps),
        "pgd": PGD(eps, steps=10, generator=g()),
        "jitter": Jitter(eps, steps=10, generator=g()),
        "square": Square(eps, n_queries=200, generator=g()),
    }


def _linear(bias: torch.Tensor) -> nn.Module:
    """2 actions on (B, 2, 2, 2) inputs: logits [w.x_0 + b_i, 0] with w = [[1, -1], [1, -1]] on channel 0.

    Channel 1 is a constant plane that says which bias the sample has (level 0.1 + 0.15 i, read back by
    rounding, so no perturbation within the ball changes it and no gradient flows through it): a model
    of independent samples, whatever subset of the batch an attack queries."""
    w = torch.tensor([1.0, -1.0, 1.0, -1.0])

    class Model(nn.Module):
        def forward(self, x):
            i = ((x[:, 1].mean(dim=(1, 2)) - 0.1) / 0.15).round().long()
            return torch.stack([x[:, 0].flatten(1) @ w + bias[i], torch.zeros(len(x))], dim=1)

    return Model()


def _linear_inputs(n: int) -> torch.Tensor:
    x = torch.full((n, 2, 2, 2), 0.5)
    x[:, 1] = (0.1 + 0.15 * torch.arange(n, dtype=torch.float32))[:, None, None]
    return x


@pytest.mark.parametrize("name", ["fgsm", "pgd", "jitter", "square"])
def test_ball_and_range(name):
    torch.manual_seed(0)
    model = nn.Sequential(nn.Flatten(), nn.Linear(3 * 8 * 8, 5))
    x = torch.rand(16, 3, 8, 8)
    x[:, 0] = torch.where(x[:, 0] > 0.5, 1.0, 0.0)  # pixels on the box edges too
    adv = _attacks()[name](model, x)
    assert adv.shape == x.shape
    assert (adv - x).abs().max() <= EPS + 1e-6
    assert adv.min() >= 0 and adv.max() <= 1
    assert all(p.grad is None for p in model.parameters())


@pytest.mark.parametrize("name", ["fgsm", "pgd", "jitter", "square"])
def test_linear_model_flips_exactly_what_the_ball_allows(name):
    """At x = 0.5 the margin w.x + b equals b and the ball can lower it by at most eps * |w|_1 = 4 eps."""
    reach = 4 * EPS
    bias = torch.tensor([0.3, 0.6, 0.9, 1.1, 1.5, 3.0]) * reach
    x = _linear_inputs(len(bias))
    model = _linear(bias)
    assert (model(x).argmax(dim=1) == 0).all()
    flipped = (model(_attacks()[name](model, x)).argmax(dim=1) == 1).tolist()
    if name == "jitter":  # once fooled, its loss shrinks the perturbation again: only the easy one is sure
        assert flipped[0] and flipped[3:] == [False, False, False]
    else:
        assert flipped == [True, True, True, False, False, False]


@pytest.mark.parametrize("name", ["pgd", "jitter", "square"])
def test_own_generator_reproducible_and_no_global_rng_use(name):
    model = nn.Sequential(nn.Flatten(), nn.Linear(2 * 5 * 5, 3))
    x = torch.rand(8, 2, 5, 5)
    state = torch.get_rng_state()
    a = _attacks(seed=3)[name](model, x)
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.equal(a, _attacks(seed=3)[name](model, x))


@pytest.mark.parametrize("cls", [FGSM, PGD, Jitter, Square])
def test_eps_outside_unit_interval_is_refused(cls):
    with pytest.raises(ValueError, match=r"eps must be in \[0, 1\], got 1.5"):
        cls(1.5)
