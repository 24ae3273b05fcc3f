"""The four attacks: the L-inf ball and [0, 1] are respected, a linear model is flipped exactly where
the ball allows it, and every random draw comes from the attack's own generator."""

import pytest
import torch
from torch import nn

from runtime.attacks import FGSM, PGD, AttackSettings, Jitter, Square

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
    """2 actions on (B, 2, 2, 2) inputs: logits [w.x_0 + b_i + 1, 1] with w = [[1, -1], [1, -1]] on channel 0,
    so the margin is w.x_0 + b_i. The common offset 1 keeps Jitter's normalised logits z / |z|_inf (eq. 11)
    a function of the margin: with logits [m, 0] they are [1, 0] for every m > 0, the loss is flat, and
    the sign of its gradient is float rounding (different on AVX2 and AVX-512 kernels).

    Channel 1 is a constant plane that says which bias the sample has (level 0.1 + 0.15 i, read back by
    rounding, so no perturbation within the ball changes it and no gradient flows through it): a model
    of independent samples, whatever subset of the batch an attack queries."""
    w = torch.tensor([1.0, -1.0, 1.0, -1.0])

    class Model(nn.Module):
        def forward(self, x):
            i = ((x[:, 1].mean(dim=(1, 2)) - 0.1) / 0.15).round().long()
            return torch.stack([x[:, 0].flatten(1) @ w + bias[i] + 1.0, torch.ones(len(x))], dim=1)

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


def _margins(frac: list[float]) -> tuple[nn.Module, torch.Tensor]:
    """The linear model at x = 0.5, whose margins are ``frac`` times what the ball can take away."""
    bias = torch.tensor(frac) * 4 * EPS  # at x = 0.5 the ball lowers w.x + b by at most eps * |w|_1 = 4 eps
    x = _linear_inputs(len(bias))
    model = _linear(bias)
    assert (model(x).argmax(dim=1) == 0).all()
    return model, x


FRACTIONS = [0.3, 0.6, 0.9, 1.1, 1.5, 3.0]


@pytest.mark.parametrize("name", ["fgsm", "pgd", "jitter", "square"])
def test_nothing_beyond_the_ball_is_flipped(name):
    """Whatever an attack's path, a sample whose margin exceeds what the ball allows stays unflipped."""
    model, x = _margins(FRACTIONS)
    flipped = (model(_attacks()[name](model, x)).argmax(dim=1) == 1).tolist()
    assert flipped[3:] == [False, False, False]


@pytest.mark.parametrize("name", ["fgsm", "pgd", "square"])
def test_linear_model_flips_exactly_what_the_ball_allows(name):
    """FGSM's one step and PGD's ten (2.5 eps of travel from any start in the ball) end on the corner
    x - eps sign(w); Square's greedy vertex search finds it within 200 queries on 4 relevant pixels."""
    model, x = _margins(FRACTIONS)
    flipped = (model(_attacks()[name](model, x)).argmax(dim=1) == 1).tolist()
    assert flipped == [True, True, True, False, False, False]


def test_jitter_ascends_eq11_towards_the_corner():
    """Jitter returns its last iterate and, once a sample is fooled, divides its loss by the perturbation's
    norm, so after several noisy steps a fooled sample may be pulled back: no final outcome of the
    default attack is guaranteed. What is: eq. 11's loss grows as the margin shrinks, so one noiseless
    step of size eps from x goes to the corner x - eps sign(w) and flips exactly what the ball allows."""
    model, x = _margins(FRACTIONS)
    attack = Jitter(EPS, alpha=EPS, steps=1, std=0.0, random_start=False)
    adv = attack(model, x)
    w = torch.tensor([[1.0, -1.0], [1.0, -1.0]])
    torch.testing.assert_close(adv[:, 0], x[:, 0] - EPS * w, rtol=0, atol=1e-6)
    assert (model(adv).argmax(dim=1) == 1).tolist() == [True, True, True, False, False, False]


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


def _square_reference(attack: Square, model, obs: torch.Tensor) -> torch.Tensor:
    """Square's loop in its general form only (gather the samples still standing, scatter back the
    improved ones), with no shortcut for a batch that is still all standing."""
    import math

    from runtime.attacks.square import margin

    x0 = obs.detach()
    images = x0 if x0.dim() == 4 else x0.reshape(x0.shape[0], 1, 1, -1)
    b, c, h, w = images.shape
    labels = model(x0).argmax(dim=1)
    stripes = attack._signs((b, c, 1, w), x0.device).to(x0.dtype).expand(b, c, h, w)
    best = (images + attack.eps * stripes).clamp(0.0, 1.0)
    best_margin = margin(model(best.reshape(x0.shape)), labels)
    for i in range(attack.n_queries):
        active = best_margin > 0
        if not active.any():
            break
        side = max(1, min(h, w, round(math.sqrt(attack.p_at(i) * h * w))))
        r = int(torch.randint(0, h - side + 1, (1,), generator=attack.generator))
        col = int(torch.randint(0, w - side + 1, (1,), generator=attack.generator))
        signs = attack._signs((b, c, 1, 1), x0.device).to(x0.dtype)
        idx = active.nonzero().squeeze(1)
        candidate = best[idx].clone()
        candidate[:, :, r:r + side, col:col + side] = (
            images[idx, :, r:r + side, col:col + side] + attack.eps * signs[idx]).clamp(0.0, 1.0)
        cand_margin = margin(model(candidate.reshape(len(idx), *x0.shape[1:])), labels[idx])
        better = cand_margin < best_margin[idx]
        best[idx[better]] = candidate[better]
        best_margin[idx[better]] = cand_margin[better]
    return best.reshape(x0.shape)


@pytest.mark.parametrize("eps", [0.01, 0.3])
def test_square_all_standing_shortcut_is_the_general_loop(eps):
    """The shortcut for a batch whose samples all still stand computes what the general gather/scatter
    loop computes, bit for bit: the same model inputs, the same draws, the same kept candidates (a small
    eps leaves every sample standing for many queries, a large one fools some early)."""
    torch.manual_seed(0)
    model = nn.Sequential(nn.Flatten(), nn.Linear(3 * 5 * 5, 16), nn.ReLU(), nn.Linear(16, 4)).eval()
    obs = torch.rand(64, 3, 5, 5)
    with torch.no_grad():
        fast = Square(eps, n_queries=40, generator=torch.Generator().manual_seed(3))(model, obs)
        reference = _square_reference(Square(eps, n_queries=40, generator=torch.Generator().manual_seed(3)), model, obs)
    assert torch.equal(fast, reference)


def test_attack_cost_per_decision_orders_the_evaluation() -> None:
    from runtime.attacks import AttackSettings

    s = AttackSettings(pgd_steps=7, jitter_steps=3, square_queries=50)
    assert [s.forwards(a) for a in ("none", "fgsm", "pgd", "jitter", "square")] == [0, 1, 7, 3, 50]


def test_restarts_keep_every_sample_one_start_fools_and_fool_more():
    """PGD from 8 random starts against a small random network, 2 steps each: the first start is the
    one-start attack's, so each sample it fools is the same tensor after 8; more samples are fooled; every
    result stays in the ball."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(16, 32), nn.Tanh(), nn.Linear(32, 4))
    obs = torch.rand(512, 16)
    clean = net(obs).argmax(dim=1)

    def attacked(restarts: int) -> torch.Tensor:
        pgd = PGD(0.05, alpha=0.01, steps=2, restarts=restarts, generator=torch.Generator().manual_seed(1))
        return pgd(net, obs)

    one, eight = attacked(1), attacked(8)
    with torch.no_grad():
        fooled_one, fooled_eight = net(one).argmax(dim=1) != clean, net(eight).argmax(dim=1) != clean
    assert torch.equal(one[fooled_one], eight[fooled_one]) and bool((fooled_eight | ~fooled_one).all())
    assert int(fooled_eight.sum()) > int(fooled_one.sum()) + 10, (int(fooled_one.sum()), int(fooled_eight.sum()))
    assert float((eight - obs).abs().max()) <= 0.05 + 1e-6 and 0 <= float(eight.min()) and float(eight.max()) <= 1


def test_every_protocol_the_language_names_is_defined_and_recorded():
    from kprlang.registry import ATTACK_PROTOCOLS
    from runtime.attacks import LOSSES, PROTOCOLS

    assert set(PROTOCOLS) == set(ATTACK_PROTOCOLS) and PROTOCOLS["paper"] == AttackSettings()
    record = PROTOCOLS["pgd50_restarts"].record("pgd50_restarts", ["fgsm", "pgd", "square"])
    assert record["name"] == "pgd50_restarts" and record["version"] >= 1 and list(record["attacks"]) == ["fgsm", "pgd", "square"]
    assert record["attacks"]["pgd"] == {"steps": 50, "restarts": 5, "step": 0.05, "step_size_of_eps": 0.05,
                                        "random_start": True, "loss": LOSSES["pgd"]}
    assert AttackSettings().of("pgd") == {"steps": 10}  # the paper's cells keep their keys
    assert PROTOCOLS["pgd50_restarts"].forwards("pgd") == 250
