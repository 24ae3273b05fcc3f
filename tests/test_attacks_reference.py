"""Our attacks against torchattacks, the paper's library, on the same model and inputs.

torchattacks pins an old `requests` and wants torchvision, which breaks beside our torch, so it is not
a dependency: install it with ``pip install --no-deps torchattacks scipy`` to run these tests (they are
skipped otherwise). FGSM and PGD must agree to float tolerance, PGD both from ``x`` and from the same
random start (our generator and torchattacks' global RNG seeded alike draw the same uniform noise); Jitter and Square (random) must reach flip rates within a few points of it.
"""

import pytest
import torch
from torch import nn

from runtime.attacks import FGSM, PGD, Jitter, Square

torchattacks = pytest.importorskip("torchattacks")


@pytest.fixture(scope="module")
def setting():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 8, 3), nn.ReLU(), nn.Flatten(), nn.Linear(8 * 14 * 14, 6)).eval()
    x = torch.rand(400, 3, 16, 16)
    with torch.no_grad():
        y = model(x).argmax(dim=1)
    return model, x, y


def _flip_rate(model, x_adv, y) -> float:
    with torch.no_grad():
        return (model(x_adv).argmax(dim=1) != y).float().mean().item()


def test_fgsm_matches(setting):
    model, x, y = setting
    ours = FGSM(0.01)(model, x, y)
    ref = torchattacks.FGSM(model, eps=0.01)(x, y)
    torch.testing.assert_close(ours, ref, atol=1e-6, rtol=0)


def test_pgd_matches_without_random_start(setting):
    model, x, y = setting
    ours = PGD(0.01, alpha=0.0025, steps=10, random_start=False)(model, x, y)
    ref = torchattacks.PGD(model, eps=0.01, alpha=0.0025, steps=10, random_start=False)(x, y)
    torch.testing.assert_close(ours, ref, atol=1e-6, rtol=0)


def test_pgd_matches_from_the_same_random_start(setting):
    model, x, y = setting
    ours = PGD(0.01, alpha=0.0025, steps=10, generator=torch.Generator().manual_seed(7))(model, x, y)
    torch.manual_seed(7)
    ref = torchattacks.PGD(model, eps=0.01, alpha=0.0025, steps=10, random_start=True)(x, y)
    assert not torch.equal(ref, PGD(0.01, alpha=0.0025, steps=10, random_start=False)(model, x, y))
    torch.testing.assert_close(ours, ref, atol=1e-6, rtol=0)


def test_jitter_flip_rate_close(setting):
    model, x, y = setting
    torch.manual_seed(1)
    ref = _flip_rate(model, torchattacks.Jitter(model, eps=0.01, alpha=0.0025, steps=10)(x, y), y)
    ours = _flip_rate(model, Jitter(0.01, alpha=0.0025, steps=10, generator=torch.Generator().manual_seed(1))(model, x, y), y)
    assert 0.05 < ref < 0.95 and abs(ours - ref) <= 0.05, (ours, ref)


def test_square_flip_rate_close(setting):
    model, x, y = setting
    ref = _flip_rate(model, torchattacks.Square(model, eps=0.01, n_queries=100, seed=0)(x, y), y)
    ours = _flip_rate(model, Square(0.01, n_queries=100, generator=torch.Generator().manual_seed(0))(model, x, y), y)
    assert 0.05 < ref < 0.95 and abs(ours - ref) <= 0.05, (ours, ref)
