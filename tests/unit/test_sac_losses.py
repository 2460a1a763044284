"""SAC's pure losses (docs/method.md §VI.E) against hand computations: the soft next-state value,
the Bellman target, the critic, actor and temperature losses, the composed discrete step and the
§VI.E policy terms. No Ray."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bidirpen_ray.algorithms.bidir_sac import losses
from bidirpen_ray.config.schema import PenaltyConfig

LN = math.log


def _phi(x: float) -> float:
    """The standard normal CDF."""
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def _transitions(**overrides: object) -> losses.Transitions:
    fields: dict[str, object] = {
        "actions": torch.tensor([1, 0]),
        "rewards": torch.tensor([1.0, 0.5]),
        "terminateds": torch.tensor([False, True]),
        "discount": 0.9,
    }
    fields.update(overrides)
    return losses.Transitions(**fields)  # type: ignore[arg-type]


def test_bellman_target_bootstraps_only_where_the_episode_goes_on() -> None:
    target = losses.bellman_target(_transitions(), torch.tensor([2.0, 3.0]))
    # 1 + 0.9 · 2; the terminal row keeps its reward only.
    torch.testing.assert_close(target, torch.tensor([2.8, 0.5]))
    # A truncated (not terminated) last row bootstraps: 0.5 + 0.9 · 3.
    goes_on = losses.bellman_target(
        _transitions(terminateds=torch.tensor([False, False])), torch.tensor([2.0, 3.0])
    )
    torch.testing.assert_close(goes_on, torch.tensor([2.8, 3.2]))
    # n-step rows carry their own γ^n.
    n_step = losses.bellman_target(
        _transitions(discount=torch.tensor([0.81, 0.9])), torch.tensor([2.0, 3.0])
    )
    torch.testing.assert_close(n_step, torch.tensor([1.0 + 0.81 * 2.0, 0.5]))


def test_bellman_target_carries_no_gradient() -> None:
    next_value = torch.tensor([2.0, 3.0], requires_grad=True)
    assert not losses.bellman_target(_transitions(), next_value).requires_grad


def test_soft_next_value_discrete_is_the_policy_weighted_soft_q() -> None:
    probs = torch.tensor([[0.5, 0.5]])
    next_q = torch.tensor([[1.0, 3.0]])
    alpha = torch.tensor([0.2])
    value = losses.soft_next_value_discrete(next_q, probs, probs.log(), alpha)
    # Σ 0.5 · (Q − 0.2 · ln 0.5) = 2 − 0.2 · ln 0.5
    assert float(value) == pytest.approx(2.0 - 0.2 * LN(0.5), rel=1e-6)
    plain = losses.soft_next_value_discrete(next_q, probs, probs.log(), alpha, backup_entropy=False)
    assert float(plain) == pytest.approx(2.0)


def test_soft_next_value_continuous_subtracts_the_entropy_bonus_when_backed_up() -> None:
    next_q, logp, alpha = torch.tensor([1.0]), torch.tensor([-1.5]), torch.tensor([0.5])
    assert float(losses.soft_next_value_continuous(next_q, logp, alpha)) == pytest.approx(1.75)
    off = losses.soft_next_value_continuous(next_q, logp, alpha, backup_entropy=False)
    assert float(off) == pytest.approx(1.0)


def test_taken_action_values_pick_the_replayed_action_for_every_head() -> None:
    q = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    actions = torch.tensor([2, 0])
    torch.testing.assert_close(losses.taken_action_values(q, actions), torch.tensor([3.0, 4.0]))
    heads = torch.stack([q, -q])  # [E = 2, B, A]
    torch.testing.assert_close(
        losses.taken_action_values(heads, actions), torch.tensor([[3.0, 4.0], [-3.0, -4.0]])
    )


def test_huber_critic_loss_is_quadratic_inside_one_and_linear_outside() -> None:
    q, target = torch.tensor([0.0, 3.0]), torch.tensor([0.5, 0.0])
    # 0.5 · 0.5² = 0.125 and 3 − 0.5 = 2.5
    assert float(losses.huber_critic_loss(q, target)) == pytest.approx((0.125 + 2.5) / 2)
    weighted = losses.huber_critic_loss(q, target, torch.tensor([2.0, 0.0]))
    assert float(weighted) == pytest.approx(0.125)


def test_td_error_is_the_mean_over_heads() -> None:
    target = torch.tensor([2.0, 0.0])
    one = losses.mean_td_error([torch.tensor([1.0, 1.0])], target)
    torch.testing.assert_close(one, torch.tensor([1.0, 1.0]))
    twin = losses.mean_td_error([torch.tensor([1.0, 1.0]), torch.tensor([5.0, 0.0])], target)
    torch.testing.assert_close(twin, torch.tensor([2.0, 0.5]))


def test_discrete_actor_loss_by_hand_and_q_gets_no_gradient() -> None:
    probs = torch.tensor([[0.25, 0.75]])
    q = torch.tensor([[1.0, 2.0]], requires_grad=True)
    alpha = torch.tensor([0.1])
    loss = losses.discrete_actor_loss(probs, probs.log(), q, alpha)
    expected = 0.25 * (0.1 * LN(0.25) - 1.0) + 0.75 * (0.1 * LN(0.75) - 2.0)
    assert float(loss) == pytest.approx(expected, rel=1e-6)
    assert not loss.requires_grad  # Q and α detached: nothing here to learn from
    # More mass on the better action lowers the loss.
    better = torch.tensor([[0.05, 0.95]])
    assert float(losses.discrete_actor_loss(better, better.log(), q, alpha)) < float(loss)


def test_continuous_actor_loss_by_hand() -> None:
    logp = torch.tensor([-1.0, -2.0], requires_grad=True)
    loss = losses.continuous_actor_loss(logp, torch.tensor([3.0, 5.0]), torch.tensor([0.5]))
    assert float(loss.detach()) == pytest.approx(((-0.5 - 3.0) + (-1.0 - 5.0)) / 2)
    loss.backward()
    assert logp.grad is not None
    torch.testing.assert_close(logp.grad, torch.tensor([0.25, 0.25]))


def test_temperature_loss_moves_alpha_towards_the_target_entropy() -> None:
    log_alpha = torch.tensor([LN(0.5)], requires_grad=True)
    log_prob = torch.tensor([-1.0, -3.0])  # entropy 2 on average
    loss = losses.temperature_loss(log_alpha, log_prob, -1.0)
    # −mean(ln 0.5 · (−1 − 1, −3 − 1)) = 3 · ln 0.5
    assert float(loss.detach()) == pytest.approx(3 * LN(0.5), rel=1e-6)
    loss.backward()
    assert log_alpha.grad is not None
    # Entropy above the target: the gradient is +3, so a descent step lowers α.
    assert float(log_alpha.grad) == pytest.approx(3.0)
    low_entropy = losses.temperature_loss(log_alpha, torch.tensor([1.0, 1.0]), -1.0)
    assert float(low_entropy.detach()) == pytest.approx(0.0, abs=1e-7)  # entropy −1 = target


def test_discrete_sac_step_by_hand() -> None:
    """One transition, two actions, twin Q: every loss of the step written out."""
    q1, q2 = torch.tensor([[1.0, 2.0]]), torch.tensor([[1.5, 0.5]])
    next_q = torch.tensor([[2.0, 4.0]])
    probs, probs_next = torch.tensor([[0.5, 0.5]]), torch.tensor([[0.25, 0.75]])
    policy = losses.DiscretePolicy(probs, probs.log(), probs_next, probs_next.log())
    batch = losses.Transitions(
        actions=torch.tensor([1]),
        rewards=torch.tensor([1.0]),
        terminateds=torch.tensor([False]),
        discount=0.9,
        weights=torch.tensor([1.0]),
    )
    log_alpha = torch.tensor([LN(0.1)])
    parts = losses.discrete_sac_losses([q1, q2], next_q, policy, batch, log_alpha, -0.5)

    next_v = 0.25 * (2.0 - 0.1 * LN(0.25)) + 0.75 * (4.0 - 0.1 * LN(0.75))
    y = 1.0 + 0.9 * next_v  # ≈ 4.16: both heads are more than 1 away (Huber's linear part)
    assert [float(c) for c in parts.critic] == pytest.approx(
        [abs(2.0 - y) - 0.5, abs(0.5 - y) - 0.5], rel=1e-6
    )
    assert float(parts.td_error) == pytest.approx((abs(2.0 - y) + abs(0.5 - y)) / 2, rel=1e-6)
    # The actor reads min(Q1, Q2) = (1.0, 0.5).
    actor = 0.5 * (0.1 * LN(0.5) - 1.0) + 0.5 * (0.1 * LN(0.5) - 0.5)
    assert float(parts.actor) == pytest.approx(actor, rel=1e-6)
    assert float(parts.temperature) == pytest.approx(-LN(0.1) * (LN(0.5) - 0.5), rel=1e-6)
    assert float(parts.alpha) == pytest.approx(0.1)

    # The policy term joins J_π only.
    with_term = losses.with_policy_term(parts, torch.tensor(0.25))
    assert float(with_term.actor) == pytest.approx(actor + 0.25, rel=1e-6)
    assert with_term.critic == parts.critic
    assert losses.with_policy_term(parts, None) is parts


def test_continuous_sac_step_uses_the_sampled_log_probs() -> None:
    sample = losses.ContinuousPolicySample(
        log_prob=torch.tensor([-1.0]), q=torch.tensor([2.0]), log_prob_next=torch.tensor([-2.0])
    )
    batch = losses.Transitions(
        actions=torch.zeros(1, 2),
        rewards=torch.tensor([0.5]),
        terminateds=torch.tensor([False]),
        discount=0.5,
    )
    parts = losses.continuous_sac_losses(
        [torch.tensor([1.0])], torch.tensor([3.0]), sample, batch, torch.tensor([LN(0.5)]), -1.0
    )
    y = 0.5 + 0.5 * (3.0 + 0.5 * 2.0)  # 2.5: one head, 1.5 away
    assert float(parts.critic[0]) == pytest.approx(abs(1.0 - y) - 0.5)
    assert float(parts.actor) == pytest.approx(0.5 * -1.0 - 2.0)
    assert float(parts.temperature) == pytest.approx(-LN(0.5) * (-1.0 - 1.0), rel=1e-6)


PENALTY = PenaltyConfig(
    enabled=True, rho=0.1, omega_f=1.0, omega_r=0.5, omega_unused=0.3, c_unused=2.0
).spec()


def test_discrete_policy_term_is_the_batch_mean_of_the_off_reference_mass() -> None:
    probs = torch.tensor([[0.5, 0.5], [0.2, 0.8]])
    batch = _transitions(
        optimal_actions=torch.tensor([[True, False], [True, False]]),
        is_reverse=torch.tensor([0.0, 1.0]),
    )
    term = losses.discrete_policy_term(probs, batch, PENALTY)
    # ρ · ω_D · ω_unused · C_unused · mass off A*: forward 0.5, reverse (ω_R = 0.5) 0.8.
    expected = (0.1 * 1.0 * 0.3 * 2.0 * 0.5 + 0.1 * 0.5 * 0.3 * 2.0 * 0.8) / 2
    assert float(term) == pytest.approx(expected, rel=1e-6)
    with pytest.raises(ValueError, match="optimal_actions"):
        losses.discrete_policy_term(probs, _transitions(), PENALTY)


def test_squashed_action_box_rescales_only_a_finite_box_other_than_the_unit_box() -> None:
    unit = losses.SquashedActionBox.for_box(-np.ones(2), np.ones(2), normalised=True)
    assert (unit.low, unit.high, unit.rescale) == (-1.0, 1.0, None)
    unbounded = losses.SquashedActionBox.for_box(
        np.array([-np.inf]), np.array([np.inf]), normalised=True
    )
    assert unbounded.rescale is None
    wide = losses.SquashedActionBox.for_box(np.zeros(1), np.full(1, 2.0), normalised=True)
    assert wide.rescale is not None
    own = losses.SquashedActionBox.for_box(np.zeros(1), np.full(1, 2.0), normalised=False)
    assert own.rescale is None
    assert float(torch.as_tensor(own.high)) == 2.0


def test_continuous_policy_term_maps_the_reference_into_the_normalised_box() -> None:
    """Env box [0, 2], a* = 1 (the middle) and tol 0.1: in [-1, 1] a* = 0 and tol = 0.1, so for
    π = tanh(N(0, 1)) the off-box probability is P(|z| > atanh 0.1) = 2 (1 − Φ(atanh 0.1))."""
    dist_inputs = torch.zeros(1, 2)
    batch = _transitions(
        actions=torch.zeros(1, 1),
        rewards=torch.zeros(1),
        terminateds=torch.zeros(1),
        reference_action=torch.tensor([[1.0]]),
        is_reverse=torch.tensor([0.0]),
    )
    box = losses.SquashedActionBox.for_box(np.zeros(1), np.full(1, 2.0), normalised=True)
    term = losses.continuous_policy_term(dist_inputs, batch, PENALTY, box)
    off = 2.0 * (1.0 - _phi(math.atanh(0.1)))
    assert float(term) == pytest.approx(0.1 * 1.0 * 0.3 * 2.0 * off, rel=1e-5)
    # A box twice as wide halves the normalised tolerance: more mass falls outside it.
    wider = losses.SquashedActionBox.for_box(np.zeros(1), np.full(1, 4.0), normalised=True)
    batch_wide = batch._replace(reference_action=torch.tensor([[2.0]]))
    off_wide = 2.0 * (1.0 - _phi(math.atanh(0.05)))
    wide_term = losses.continuous_policy_term(dist_inputs, batch_wide, PENALTY, wider)
    assert float(wide_term) == pytest.approx(0.1 * 0.3 * 2.0 * off_wide, rel=1e-5)
    assert float(wide_term) > float(term)
