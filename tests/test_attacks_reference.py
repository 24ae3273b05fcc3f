"""Our attacks against torchattacks, the paper's library, on the same model and inputs.

torchattacks pins an old `requests` and wants torchvision, which breaks beside our torch, so it is not
a dependency: install it with ``pip install --no-deps torchattacks scipy`` to run these tests (they are
skipped otherwise). FGSM and PGD must agree to float tolerance, PGD both from ``x`` and from the same
random start (our generator and torchattacks' global RNG seeded alike draw the same uniform noise); Jitter and Square (random) must reach flip rates within a few points of it.

Signs of gradients are compared, so rounding matters. We ascend the summed cross-entropy, torchattacks
the mean; with a batch of 512 = 2**9 states the mean's gradient is exactly 2**-9 times the sum's (every
backward op is linear in the upstream gradient, and a power-of-two scale commutes with rounding), so
both see bit-identical signs at the same point. PGD's iterates still differ by rounding (its random start
and projection do the same maths in other float operations: up to 3e-8 apart under the DEFAULT kernels),
and from points an ulp apart a gradient entry within rounding of zero, or a ReLU input within rounding of
its kink, can step the other way; see `_ties`.
"""

import pytest
import torch
from torch import nn
from torch.nn import functional as F

from runtime.attacks import FGSM, PGD, Jitter, Square

torchattacks = pytest.importorskip("torchattacks")


@pytest.fixture(scope="module")
def setting():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 8, 3), nn.ReLU(), nn.Flatten(), nn.Linear(8 * 14 * 14, 6)).eval()
    x = torch.rand(512, 3, 16, 16)  # a power of two: see the module docstring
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
    # One gradient at x itself, bit-identical up to the 2**-9 scale: no tie can part the two signs.
    torch.testing.assert_close(ours, ref, atol=1e-6, rtol=0)


def _ties(model, y, iterates, grad_tol: float = 1e-5, relu_tol: float = 1e-6) -> torch.Tensor:
    """(B,) bool: the samples whose PGD path (its iterates before each step) meets a tie that float
    rounding may break either way, i.e. where ours and torchattacks may part although both are right:

    * a nonzero input-gradient entry within ``grad_tol`` of the sample's largest |entry|. Between the two
      codes at points up to 3e-8 apart the gradient differs by <= 4.5e-7 of that largest entry (measured
      even between the sum- and mean-reduced losses at batch 400); 1e-5 leaves 20x of room. Entries that
      are exactly zero are structural (no active ReLU reaches the pixel) and zero in both codes;
    * a conv pre-activation within ``relu_tol`` of the ReLU's kink: 3e-8 of input moves a 27-tap
      pre-activation (|w| <= 1/sqrt(27)) by <= 1.6e-7, its rounding by ~3e-7.

    On the fixture 73 (from x) and 92 (random start) of the 512 samples are flagged.
    """
    ties = torch.zeros(len(y), dtype=torch.bool)
    for x in iterates:
        x = x.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(F.cross_entropy(model(x), y, reduction="sum"), x)
        grad = grad.flatten(1).abs()
        ties |= ((grad > 0) & (grad <= grad_tol * grad.amax(dim=1, keepdim=True))).any(dim=1)
        with torch.no_grad():
            ties |= (model[0](x).flatten(1).abs() <= relu_tol).any(dim=1)
    return ties


def _assert_same_path(model, x, y, pgd, ref) -> None:
    """``pgd(steps, alpha)``: our PGD; its outputs for 0 (alpha = 0: the start itself) to 9 steps are the
    points where its 10 steps took their gradients. Every sample whose path meets no tie must agree with
    torchattacks; the tie-flagged ones (at most a fifth) are left out of the comparison."""
    ours = pgd(10, 0.0025)(model, x, y)
    path = [pgd(1, 0.0)(model, x, y)] + [pgd(k, 0.0025)(model, x, y) for k in range(1, 10)]
    ties = _ties(model, y, path)
    assert ties.float().mean() <= 0.2, ties.sum()
    torch.testing.assert_close(ours[~ties], ref[~ties], atol=1e-6, rtol=0)


def test_pgd_matches_without_random_start(setting):
    model, x, y = setting
    ref = torchattacks.PGD(model, eps=0.01, alpha=0.0025, steps=10, random_start=False)(x, y)
    _assert_same_path(model, x, y, lambda steps, alpha: PGD(0.01, alpha=alpha, steps=steps, random_start=False), ref)


def test_pgd_matches_from_the_same_random_start(setting):
    model, x, y = setting
    torch.manual_seed(7)
    ref = torchattacks.PGD(model, eps=0.01, alpha=0.0025, steps=10, random_start=True)(x, y)
    assert not torch.equal(ref, PGD(0.01, alpha=0.0025, steps=10, random_start=False)(model, x, y))
    _assert_same_path(model, x, y, lambda steps, alpha: PGD(0.01, alpha=alpha, steps=steps,
                                                            generator=torch.Generator().manual_seed(7)), ref)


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
