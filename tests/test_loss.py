"""The curriculum loss on hand-computed cases (paper Eq. 5 and 6, Table 4 strategies)."""

import pytest
import torch

from core.loss import curriculum_loss, sample_classes, sample_weights, sgn

# One sample of every class for each sign of the truth s (δ = 0.1 leaves these unclamped):
#   s > 0: f < 0 hard, 0 <= f <= s semi-hard, f > s easy
#   s < 0: f >= 0 hard, s < f < 0 semi-hard, f <= s easy
S = torch.tensor([0.05, 0.05, 0.05, -0.05, -0.05, -0.05])
F = torch.tensor([-0.02, 0.03, 0.08, 0.01, -0.03, -0.09])
CLASSES = ["hard", "semi", "easy", "hard", "semi", "easy"]


def test_sgn_of_zero_is_plus_one():
    assert sgn(torch.tensor([0.0, -0.0, 1e-9, -1e-9])).tolist() == [1, 1, 1, -1]


def test_every_sample_class():
    hard, semi, easy = sample_classes(F, S)
    got = ["hard" if h else "semi" if s else "easy"
           for h, s in zip(hard, semi, strict=True)]
    assert got == CLASSES
    assert not (hard & semi).any() and not (hard & easy).any() and not (semi & easy).any()


def test_boundary_cases_follow_eq6():
    # f == s: sgn(s - f) = sgn(0) = +1, so for s > 0 the weight is raised; for s < 0 it is
    # lowered. f = 0 with s < 0 has the wrong sign (sgn(0) = +1): hard.
    s = torch.tensor([0.05, -0.05, -0.05])
    f = torch.tensor([0.05, -0.05, 0.0])
    w = sample_weights(f, s, 0.5)
    assert w.tolist() == pytest.approx([1.5, 0.5, 1.5])
    hard, _, _ = sample_classes(f, s)
    assert hard.tolist() == [False, False, True]


@pytest.mark.parametrize("strategy, expected", [
    (("up", "up", "down"), [1.2, 1.2, 0.8]),      # the paper: H↑ S↑ E↓
    (("keep", "keep", "keep"), [1.0, 1.0, 1.0]),  # degenerates to Ours-Sur
    (("up", "keep", "keep"), [1.2, 1.0, 1.0]),
    (("keep", "up", "down"), [1.0, 1.2, 0.8]),
    (("down", "down", "up"), [0.8, 0.8, 1.2]),
])
def test_strategies(strategy, expected):
    w = sample_weights(F, S, 0.2, *strategy)
    by_class = dict(zip(CLASSES, w.tolist(), strict=True))
    assert [by_class["hard"], by_class["semi"], by_class["easy"]] == pytest.approx(expected)


def test_eq6_formula_matches_classes():
    lam = 0.3
    expected = 1 + lam * sgn(S) * sgn(S - F)
    assert torch.allclose(sample_weights(F, S, lam), expected)


def test_loss_values_by_hand():
    # |f - s| = .07 .02 .03 .06 .02 .04; with ε = .025: .045 0 .005 .035 0 .015
    eps, lam = 0.025, 0.5
    l_eps = torch.tensor([0.045, 0.0, 0.005, 0.035, 0.0, 0.015])
    w = torch.tensor([1.5, 1.5, 0.5, 1.5, 1.5, 0.5])
    got = curriculum_loss(F, S, epsilon=eps, lam=lam)
    assert got.item() == pytest.approx((w * l_eps).mean().item(), rel=1e-5)
    plain = curriculum_loss(F, S, epsilon=0.0, lam=0.0)
    assert plain.item() == pytest.approx((F - S).abs().mean().item(), rel=1e-5)


def test_clamp_delta():
    # Both far outside ±δ on the same side: no loss; opposite sides: 2δ.
    f = torch.tensor([0.9, -0.9])
    s = torch.tensor([0.5, 0.5])
    assert curriculum_loss(f, s, epsilon=0.0, lam=0.0, delta=0.1).item() == pytest.approx(0.1)


def test_weights_carry_no_gradient_but_loss_does():
    f = F.clone().requires_grad_(True)
    curriculum_loss(f, S, epsilon=0.0, lam=0.5).backward()
    # d/df of w|f - s| is w·sign(f - s): the weights enter as constants.
    w = sample_weights(F, S, 0.5)
    assert torch.allclose(f.grad, w * torch.sign(F - S) / len(F))
