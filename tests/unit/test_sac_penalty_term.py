"""The §VI.E policy-objective penalty of SAC/RLPD against hand computations (no Ray started)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bidirpen_ray import penalties
from bidirpen_ray.algorithms.bidir_sac.policy_penalty import (
    policy_penalty_is_active,
    sac_policy_penalty,
)
from bidirpen_ray.config.schema import PenaltyConfig
from bidirpen_ray.specs import PenaltySpec

# Built by the schema, which holds every default and range check.
PENALTY = PenaltyConfig(
    rho=0.1,
    omega_f=0.8,
    omega_r=0.4,
    omega_dev=0.7,
    omega_unused=0.3,
    c_unused=2.0,
    norm="l2",
    threshold=None,
    reduce="sum",
    unused_mode="off_reference",
    action_tolerance=0.1,
).spec()


def test_policy_term_equals_hand_computation() -> None:
    probs = torch.tensor([[0.5, 0.3, 0.2], [0.1, 0.1, 0.8], [0.0, 1.0, 0.0]])
    a_star = torch.tensor([[True, False, False], [False, True, True], [True, False, True]])
    is_reverse = torch.tensor([0.0, 1.0, 1.0])
    # ρ · ω_D · ω_unused · C_unused · Σ_{a ∉ A*} π(a|s), written out:
    expected = [
        0.1 * 0.8 * 0.3 * 2.0 * (0.3 + 0.2),  # forward, off-reference mass 0.5
        0.1 * 0.4 * 0.3 * 2.0 * 0.1,  # reverse, mass 0.1
        0.1 * 0.4 * 0.3 * 2.0 * 1.0,  # reverse, all mass off-reference
    ]
    out = sac_policy_penalty(probs, a_star, is_reverse, PENALTY)
    assert out.shape == (3,)
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-6)


def test_policy_term_has_the_gradient_of_the_expected_penalty() -> None:
    logits = torch.tensor([[0.2, -0.4, 1.0]], requires_grad=True)
    a_star = torch.tensor([[False, True, False]])
    out = sac_policy_penalty(torch.softmax(logits, -1), a_star, torch.tensor([0.0]), PENALTY)
    out.sum().backward()
    assert logits.grad is not None
    # Lowering the mass on the optimal action raises the penalty: its logit's gradient is < 0,
    # the off-reference logits' gradients are > 0.
    grad = logits.grad[0]
    assert grad[1] < 0 < grad[0]
    assert grad[2] > 0


def test_policy_term_is_zero_on_optimal_policies_and_the_deviation_weight_is_irrelevant() -> None:
    probs = torch.tensor([[0.0, 0.6, 0.4]])
    a_star = torch.tensor([[False, True, True]])
    out = sac_policy_penalty(probs, a_star, torch.tensor([1.0]), PENALTY)
    assert out.item() == 0.0
    # ω_dev does not enter (the deviation share is constant in π, §VI.E docstring).
    heavy_dev = PENALTY.model_copy(update={"omega_dev": 100.0})
    probs2 = torch.tensor([[0.5, 0.25, 0.25]])
    assert sac_policy_penalty(probs2, a_star, torch.tensor([1.0]), heavy_dev).item() == (
        pytest.approx(sac_policy_penalty(probs2, a_star, torch.tensor([1.0]), PENALTY).item())
    )


@pytest.mark.parametrize(
    ("penalty", "enabled", "active"),
    [
        (None, True, False),  # penalty off: no term
        (PENALTY, False, False),  # algorithm.sac.policy_penalty: false
        (PENALTY.model_copy(update={"unused_mode": "coverage"}), True, False),  # no per-state term
        (PENALTY.model_copy(update={"unused_mode": "none"}), True, False),
        (PENALTY, True, True),
    ],
)
def test_policy_term_is_active_only_with_the_penalty_and_the_switch(
    penalty: PenaltySpec | None, enabled: bool, active: bool
) -> None:
    assert policy_penalty_is_active(penalty, enabled) is active


def test_rho_zero_gives_zero() -> None:
    probs = torch.full((4, 8), 1 / 8)
    a_star = torch.zeros((4, 8), dtype=torch.bool)
    out = sac_policy_penalty(probs, a_star, torch.zeros(4), PENALTY.model_copy(update={"rho": 0.0}))
    assert torch.equal(out, torch.zeros(4))


def test_expected_unused_penalty_matches_a_loop_over_actions_in_both_backends() -> None:
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.ones(5), size=(3, 4))
    mask = rng.random((3, 4, 5)) < 0.4
    loop = np.zeros((3, 4))
    for b in range(3):
        for t in range(4):
            loop[b, t] = sum(1.5 * probs[b, t, a] for a in range(5) if not mask[b, t, a])
    np_out = penalties.expected_unused_action_off_reference(probs, mask, c_unused=1.5)
    torch_out = penalties.expected_unused_action_off_reference(
        torch.as_tensor(probs), torch.as_tensor(mask), c_unused=1.5
    )
    np.testing.assert_allclose(np_out, loop)
    np.testing.assert_allclose(torch_out.numpy(), loop)


def test_expected_unused_penalty_rejects_bad_inputs() -> None:
    probs = np.full((2, 3), 1 / 3)
    with pytest.raises(ValueError, match="boolean"):
        penalties.expected_unused_action_off_reference(probs, np.ones((2, 3)), c_unused=1.0)
    with pytest.raises(ValueError, match="same shape"):
        penalties.expected_unused_action_off_reference(
            probs, np.ones((2, 4), dtype=bool), c_unused=1.0
        )
    with pytest.raises(ValueError, match=">= 0"):
        penalties.expected_unused_action_off_reference(
            probs, np.ones((2, 3), dtype=bool), c_unused=-1.0
        )
