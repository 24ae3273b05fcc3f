"""Attack-agnostic adversarial training: the union adversary and its place in the DQN objective."""

import pytest
import torch
from torch import nn

from runtime.envs.goalgrid import MAIN_REWARD, GoalGridBatch
from runtime.learn.adversarial import AdversarialConfig, UnionAdversary
from runtime.learn.dqn import DQNConfig, train_dqn

CONFIG = DQNConfig.smoke(total_steps=1_600, learning_starts=400)


def MAKE(n, rng):  # noqa: N802  (the training env factory of the main task)
    return GoalGridBatch(n, MAIN_REWARD, seed=rng)


def _weights(net: nn.Module) -> list[torch.Tensor]:
    return list(net.state_dict().values())


def test_union_adversary_samples_every_attack_inside_the_ball_from_its_own_generator():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Flatten(), nn.Linear(2 * 4 * 4, 3))
    x = torch.rand(32, 2, 4, 4)
    adversary = UnionAdversary(AdversarialConfig(eps=0.05, seed=7))
    state = torch.get_rng_state()
    outs = [adversary(model, x) for _ in range(40)]
    assert torch.equal(torch.get_rng_state(), state)
    assert set(adversary.counts) == {"fgsm", "pgd", "jitter", "square"} and min(adversary.counts.values()) > 0
    assert sum(adversary.counts.values()) == 40
    for adv in outs:
        assert (adv - x).abs().max() <= 0.05 + 1e-6 and adv.min() >= 0 and adv.max() <= 1
    again = UnionAdversary(AdversarialConfig(eps=0.05, seed=7))
    assert all(torch.equal(a, again(model, x)) for a in outs)
    assert all(p.grad is None for p in model.parameters())


def test_bad_adversarial_settings_are_refused_with_the_value():
    with pytest.raises(ValueError, match="unknown attack 'cw'"):
        UnionAdversary(AdversarialConfig(eps=0.1, attacks=("fgsm", "cw")))
    with pytest.raises(ValueError, match=r"eps must be in \[0, 1\], got 2.0"):
        UnionAdversary(AdversarialConfig(eps=2.0))
    with pytest.raises(ValueError, match="clean_weight must be in"):
        UnionAdversary(AdversarialConfig(eps=0.1, clean_weight=1.5))


class _Identity:
    """An adversary that does not perturb: w * TD + (1 - w) * TD is the plain TD loss again, and its
    gradient is the plain one bit for bit on any CPU: w = 0.5 is a power of two, which commutes with
    every rounding of the (linear) backward pass, so each branch's gradient is exactly half the plain
    one and their sum is exact. Another w would make the weights equal only to rounding."""

    clean_weight = 0.5

    def __call__(self, model, obs):
        return obs


def test_the_objective_mixes_clean_and_adversarial_td_losses():
    plain, _ = train_dqn(MAKE, CONFIG)
    same, _ = train_dqn(MAKE, CONFIG, adversary=_Identity())
    assert all(torch.equal(a, b) for a, b in zip(_weights(plain), _weights(same)))
    union = UnionAdversary(AdversarialConfig(eps=0.05, seed=3))
    robust, _ = train_dqn(MAKE, CONFIG, adversary=union)
    assert not all(torch.equal(a, b) for a, b in zip(_weights(plain), _weights(robust)))
    assert sum(union.counts.values()) > 0 and min(union.counts.values()) > 0
    again, _ = train_dqn(MAKE, CONFIG, adversary=UnionAdversary(AdversarialConfig(eps=0.05, seed=3)))
    assert all(torch.equal(a, b) for a, b in zip(_weights(robust), _weights(again)))
