"""The PPO family's Ray-free losses (docs/method.md, "PPO: dual value heads" and "KL and
Lagrangian baselines for PPO"), each against numbers worked out by hand."""

from __future__ import annotations

import math

import pytest
import torch

from bidirpen_ray.algorithms.bidir_ppo.losses import (
    ActionDistribution,
    CriticTerms,
    PolicyTerms,
    PPOBatch,
    clipped_surrogate,
    combined_value,
    cost_value_loss,
    dual_critic_terms,
    kl_to_target,
    lagrangian_advantages,
    masked_mean,
    policy_terms,
    ppo_objective,
    single_critic_terms,
    updated_multiplier,
)


class Categorical:
    """A categorical distribution with the three methods the losses call."""

    def __init__(self, probs: list[list[float]]) -> None:
        self.dist = torch.distributions.Categorical(probs=torch.tensor(probs))

    def logp(self, value: torch.Tensor) -> torch.Tensor:
        return self.dist.log_prob(value)

    def entropy(self) -> torch.Tensor:
        return self.dist.entropy()

    def kl(self, other: ActionDistribution) -> torch.Tensor:
        assert isinstance(other, Categorical)
        return torch.distributions.kl_divergence(self.dist, other.dist)


def close(actual: torch.Tensor, expected: list[list[float]] | list[float] | float) -> None:
    torch.testing.assert_close(actual, torch.tensor(expected), rtol=1e-6, atol=1e-6)


# -- masked mean ---------------------------------------------------------------------------------
def test_masked_mean_runs_over_the_masked_rows_only() -> None:
    x = torch.tensor([1.0, 2.0, 3.0, 4.0])
    close(masked_mean(x, None), 2.5)
    close(masked_mean(x, torch.tensor([True, False, True, False])), 2.0)  # (1 + 3) / 2
    close(masked_mean(x, torch.tensor([False, False, False, True])), 4.0)


# -- the actor -----------------------------------------------------------------------------------
def test_clipped_surrogate_takes_the_pessimistic_side_of_the_clip() -> None:
    advantages = torch.tensor([1.0, 1.0, -1.0, -1.0])
    ratio = torch.tensor([1.5, 0.5, 1.5, 0.5])
    # ε = 0.2: min(1.5, 1.2), min(0.5, 0.8), min(-1.5, -1.2), min(-0.5, -0.8)
    close(clipped_surrogate(advantages, ratio, 0.2), [1.2, 0.5, -1.5, -0.8])
    # A wider clip lets the first row's ratio through.
    close(clipped_surrogate(advantages, ratio, 0.6), [1.5, 0.5, -1.5, -0.5])


def test_clipped_surrogate_has_no_gradient_beyond_the_clip() -> None:
    ratio = torch.tensor([1.5, 1.1], requires_grad=True)
    clipped_surrogate(torch.tensor([2.0, 2.0]), ratio, 0.2).sum().backward()
    assert ratio.grad is not None
    close(ratio.grad, [0.0, 2.0])  # clipped at 1.2 → constant; inside → d(A r)/dr = A


def test_policy_terms_by_hand() -> None:
    current = Categorical([[0.5, 0.5]])
    previous = Categorical([[0.25, 0.75]])
    batch = PPOBatch(
        actions=torch.tensor([0]),
        old_logp=torch.tensor([math.log(0.25)]),
        advantages=torch.tensor([1.0]),
        value_targets=torch.tensor([0.0]),
    )
    terms = policy_terms(batch, current, previous, clip_param=0.2, use_kl_loss=True)
    close(terms.ratio, [2.0])  # 0.5 / 0.25
    close(terms.surrogate, [1.2])  # min(2 · 1, 1.2 · 1)
    close(terms.entropy, [math.log(2.0)])
    # KL(π_old ‖ π_θ) = Σ π_old ln(π_old / π_θ)
    close(terms.kl_old, 0.25 * math.log(0.5) + 0.75 * math.log(1.5))
    off = policy_terms(batch, current, previous, clip_param=0.2, use_kl_loss=False)
    close(off.kl_old, 0.0)
    close(off.surrogate, [1.2])


# -- the critic ----------------------------------------------------------------------------------
def test_combined_value_weighs_the_forward_head_by_alpha() -> None:
    heads = torch.tensor([[1.0, 3.0]])
    close(combined_value(heads, 0.25), [2.5])  # 0.25 · 1 + 0.75 · 3
    close(combined_value(heads, 1.0), [1.0])  # V_C = V_F
    close(combined_value(heads, 0.0), [3.0])  # V_C = V_R


def test_single_critic_squared_error_and_clip() -> None:
    terms = single_critic_terms(
        torch.tensor([1.0, 4.0]), torch.tensor([2.0, 0.0]), vf_clip_param=10.0
    )
    close(terms.values, [1.0, 4.0])
    close(terms.vf_loss, [1.0, 16.0])
    close(terms.vf_loss_clipped, [1.0, 10.0])


def test_dual_critic_trains_v_c_on_all_rows_and_each_head_on_its_direction() -> None:
    heads = torch.tensor([[1.0, 3.0], [1.0, 3.0]])  # V_F = 1, V_R = 3 on both rows
    targets = torch.tensor([1.0, 1.0])
    forward_then_reverse = torch.tensor([False, True])
    terms = dual_critic_terms(heads, forward_then_reverse, targets, alpha=0.5, vf_clip_param=10.0)
    close(terms.values, [2.0, 2.0])  # V_C = ½ · 1 + ½ · 3
    # forward row: ½ (2 − 1)² + ½ (V_F − 1)² = 0.5; reverse row: ½ (2 − 1)² + ½ (V_R − 1)² = 2.5
    close(terms.vf_loss, [0.5, 2.5])
    close(terms.vf_loss_clipped, [0.5, 2.5])
    # Swapping the directions swaps the own-head terms.
    swapped = dual_critic_terms(
        heads, ~forward_then_reverse, targets, alpha=0.5, vf_clip_param=10.0
    )
    close(swapped.vf_loss, [2.5, 0.5])
    # α moves V_C: 0.25 · 1 + 0.75 · 3 = 2.5 → ½ (1.5)² + ½ · 0 = 1.125 on the forward row.
    shifted = dual_critic_terms(heads, forward_then_reverse, targets, alpha=0.25, vf_clip_param=1.0)
    close(shifted.vf_loss, [1.125, 0.5 * 1.5**2 + 0.5 * 4.0])
    close(shifted.vf_loss_clipped, [1.0, 1.0])  # RLlib's value clip


def test_dual_critic_gradient_reaches_the_other_head_only_through_v_c() -> None:
    heads = torch.tensor([[1.0, 3.0]], requires_grad=True)
    dual_critic_terms(
        heads, torch.tensor([False]), torch.tensor([1.0]), alpha=0.5, vf_clip_param=10.0
    ).vf_loss.sum().backward()
    assert heads.grad is not None
    # d/dV_F: ½ · 2 (V_C − R) · α + ½ · 2 (V_F − R) = 0.5 + 0; d/dV_R: (V_C − R)(1 − α) = 0.5
    close(heads.grad, [[0.5, 0.5]])


# -- the objective and PPO + KL ------------------------------------------------------------------
def _terms() -> tuple[PolicyTerms, CriticTerms]:
    policy = PolicyTerms(
        ratio=torch.tensor([1.0, 1.0]),
        surrogate=torch.tensor([1.2, 0.5]),
        entropy=torch.tensor([0.5, 1.0]),
        kl_old=torch.tensor(0.5),
    )
    critic = CriticTerms(
        values=torch.zeros(2),
        vf_loss=torch.tensor([1.0, 20.0]),
        vf_loss_clipped=torch.tensor([1.0, 10.0]),
    )
    return policy, critic


def test_ppo_objective_by_hand() -> None:
    policy, critic = _terms()
    # rows: −1.2 + 0.5 · 1 − 0.1 · 0.5 = −0.75 and −0.5 + 0.5 · 10 − 0.1 · 1 = 4.4
    objective = ppo_objective(
        policy, critic, None, vf_loss_coeff=0.5, entropy_coeff=0.1, kl_coeff=None
    )
    close(objective, (-0.75 + 4.4) / 2)
    with_kl = ppo_objective(
        policy, critic, None, vf_loss_coeff=0.5, entropy_coeff=0.1, kl_coeff=0.2
    )
    close(with_kl, (-0.75 + 4.4) / 2 + 0.2 * 0.5)
    masked = ppo_objective(
        policy,
        critic,
        torch.tensor([True, False]),
        vf_loss_coeff=0.5,
        entropy_coeff=0.1,
        kl_coeff=None,
    )
    close(masked, -0.75)


def test_kl_to_target_is_kl_of_the_policy_from_the_target() -> None:
    current = Categorical([[0.5, 0.5], [0.5, 0.5]])
    target = Categorical([[0.25, 0.75], [0.5, 0.5]])
    # row 0: ½ ln(0.5 / 0.25) + ½ ln(0.5 / 0.75); row 1: 0
    row0 = 0.5 * math.log(2.0) + 0.5 * math.log(2.0 / 3.0)
    close(kl_to_target(current, target, None), row0 / 2)
    close(kl_to_target(current, target, torch.tensor([True, False])), row0)
    # The other direction, KL(π_target ‖ π_θ), is another number: the order is the paper's.
    reverse = 0.25 * math.log(0.5) + 0.75 * math.log(1.5)
    assert abs(row0 - reverse) > 1e-3
    close(kl_to_target(target, current, torch.tensor([True, False])), reverse)


# -- PPO-Lagrangian ------------------------------------------------------------------------------
def test_lagrangian_advantages_by_hand() -> None:
    reward = torch.tensor([1.0, 2.0])
    cost = torch.tensor([1.0, -1.0])
    close(lagrangian_advantages(reward, cost, torch.tensor(1.0)), [0.0, 1.5])  # (A^r − A^c) / 2
    close(lagrangian_advantages(reward, cost, torch.tensor(0.0)), [1.0, 2.0])  # λ_L = 0: A^r
    close(lagrangian_advantages(reward, cost, torch.tensor(3.0)), [-0.5, 1.25])  # (A^r − 3 A^c) / 4


def test_cost_value_loss_by_hand() -> None:
    values, targets = torch.tensor([1.0, 3.0]), torch.tensor([0.0, 1.0])
    close(cost_value_loss(values, targets, None), 2.5)  # (1 + 4) / 2
    close(cost_value_loss(values, targets, torch.tensor([False, True])), 4.0)


@pytest.mark.parametrize(
    ("multiplier", "episode_cost", "expected"),
    [
        (1.0, 3.0, 2.0),  # 1 + 0.5 (3 − 1)
        (1.0, 1.0, 1.0),  # at the limit: unchanged
        (0.2, 0.0, 0.0),  # 0.2 + 0.5 (0 − 1) = −0.3 → clipped at 0
        (1.0, 9.0, 4.0),  # 1 + 0.5 (9 − 1) = 5 → clipped at λ_max = 4
    ],
)
def test_multiplier_update_by_hand(multiplier: float, episode_cost: float, expected: float) -> None:
    updated = updated_multiplier(
        torch.tensor(multiplier),
        episode_cost,
        cost_limit=1.0,
        multiplier_lr=0.5,
        multiplier_max=4.0,
    )
    close(updated, expected)
