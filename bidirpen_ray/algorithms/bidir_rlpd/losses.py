"""RLPD's own loss parts (Ball et al. 2023; docs/method.md §VI.B). Ray-free.

RLPD is SAC (:mod:`~bidirpen_ray.algorithms.bidir_sac.losses`: the soft next-state value, the
Bellman target, the actor, temperature and §VI.E policy-term losses are shared) plus

* a critic **ensemble** of E heads with a REDQ-style target: ``Q̂'(s', ·) = min_{i∈𝒵} Q'_i(s', ·)``
  over a uniformly random subset 𝒵 of M target heads (:func:`subset_min_target`), each head
  regressing on the one target y with the (importance-weighted) squared error
  (:func:`ensemble_critic_loss`); the actor reads the ensemble mean;
* the **demo rows** of each batch (symmetric sampling) and, with β > 0, §VI.B's distillation
  term ``β · mean_{demo rows} −log π(a_demo|s)`` -- ``KL(π_teacher ‖ π_θ)`` up to the teacher's
  constant entropy, the demonstrator as teacher (:func:`discrete_distill_loss`,
  :func:`continuous_distill_loss`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, Protocol

import torch

from bidirpen_ray.algorithms.bidir_sac.losses import (
    DiscretePolicy,
    Transitions,
    bellman_target,
    soft_next_value_continuous,
    soft_next_value_discrete,
    taken_action_values,
)

#: Demo actions are clipped this far (as a share of the half-width) inside the action box before
#: ``log π``: the tanh squash is not invertible on the boundary, and motion-planning demos sit on
#: it (PushCube's gripper action is exactly 1).
DISTILL_ACTION_MARGIN = 1e-3


class BoxDistribution(Protocol):
    """A distribution over a box (RLlib's ``TorchSquashedGaussian`` is one)."""

    low: float
    high: float

    def logp(self, value: torch.Tensor) -> torch.Tensor: ...


class EnsembleCriticLoss(NamedTuple):
    """The ensemble's loss, every head's Q(s, a) ``[E, B]`` and the target y ``[B]``."""

    loss: torch.Tensor
    q_taken: torch.Tensor
    target: torch.Tensor


def subset_min_target(
    target_all: torch.Tensor, subset_size: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``min_{i∈𝒵} Q'_i``: the minimum over a uniformly random subset 𝒵 of the heads (axis 0)
    of size ``subset_size`` (REDQ, Chen et al. 2021; RLPD's M = 2). One ``randperm`` draw."""
    subset = torch.randperm(target_all.shape[0], generator=generator, device=target_all.device)
    return target_all[subset[:subset_size]].min(dim=0).values


def ensemble_critic_loss(
    q_taken: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """``mean_{i, B} w · (Q_i(s, a) − y)²`` over ``[E, B]`` heads and the target ``[B]``."""
    squared = (q_taken - target) ** 2
    if weights is not None:
        squared = weights.to(q_taken.dtype) * squared
    return squared.mean()


def discrete_ensemble_critic_loss(
    q_all: torch.Tensor,
    target_next_all: torch.Tensor,
    policy: DiscretePolicy,
    transitions: Transitions,
    alpha: torch.Tensor,
    *,
    subset_size: int,
    backup_entropy: bool,
) -> EnsembleCriticLoss:
    """The ensemble's loss for categorical actions: heads ``Q_i(s, ·)`` ``[E, B, A]``, target
    heads ``Q'_i(s', ·)`` ``[E, B, A]``; ``y = r' + γ^n (1 − d) Σ_a' π(a'|s') (Q̂'(s', a') −
    [α log π(a'|s')])``."""
    next_q = subset_min_target(target_next_all, subset_size)
    next_value = soft_next_value_discrete(
        next_q, policy.probs_next, policy.log_probs_next, alpha, backup_entropy=backup_entropy
    )
    q_taken = taken_action_values(q_all, transitions.actions)
    target = bellman_target(transitions, next_value)
    loss = ensemble_critic_loss(q_taken, target, transitions.weights)
    return EnsembleCriticLoss(loss, q_taken, target)


def continuous_ensemble_critic_loss(
    q_all: torch.Tensor,
    target_next_all: torch.Tensor,
    log_prob_next: torch.Tensor,
    transitions: Transitions,
    alpha: torch.Tensor,
    *,
    subset_size: int,
    backup_entropy: bool,
) -> EnsembleCriticLoss:
    """The ensemble's loss for continuous actions: heads ``Q_i(s, a)`` ``[E, B]``, target heads
    ``Q'_i(s', a')`` ``[E, B]`` at a' ∼ π(·|s') with ``log π(a'|s')`` ``[B]``;
    ``y = r' + γ^n (1 − d) (Q̂'(s', a') − [α log π(a'|s')])``."""
    next_q = subset_min_target(target_next_all, subset_size)
    next_value = soft_next_value_continuous(
        next_q, log_prob_next, alpha, backup_entropy=backup_entropy
    )
    target = bellman_target(transitions, next_value)
    loss = ensemble_critic_loss(q_all, target, transitions.weights)
    return EnsembleCriticLoss(loss, q_all, target)


def _demo_rows(transitions: Transitions, beta: float) -> torch.Tensor | None:
    """The demo-row mask, or None where the distillation term is off (β = 0, no demo rows)."""
    if beta <= 0 or transitions.is_demo is None:
        return None
    demo = transitions.is_demo > 0.5
    return demo if bool(demo.any()) else None


def discrete_distill_loss(
    log_probs: torch.Tensor, transitions: Transitions, beta: float
) -> torch.Tensor | None:
    """``β · mean_{demo rows} −log π(a_demo|s)`` from log π(·|s) ``[B, A]`` (the demo actions'
    cross-entropy); None when β is 0 or the batch has no demo rows."""
    demo = _demo_rows(transitions, beta)
    if demo is None:
        return None
    actions = transitions.actions[demo]
    nll = -log_probs[demo].gather(-1, actions.to(torch.int64).view(-1, 1)).squeeze(-1)
    return beta * nll.mean()


def continuous_distill_loss(
    dist_inputs: torch.Tensor,
    transitions: Transitions,
    beta: float,
    distribution: Callable[[torch.Tensor], BoxDistribution],
) -> torch.Tensor | None:
    """``β · mean_{demo rows} −log π(a_demo|s)`` for the policy ``distribution(dist_inputs)``
    (μ ‖ log σ, ``[B, 2D]``); None when β is 0 or the batch has no demo rows.

    The scale is held fixed (log σ detached: the gradient reaches the location only): SAC's
    temperature keeps the entropy at its target, and a term that also narrowed σ made α climb
    steadily (1.0 → 1.37 in 3k PushCube updates). Demo actions are clipped
    :data:`DISTILL_ACTION_MARGIN` inside the box, where the squash is invertible.
    """
    demo = _demo_rows(transitions, beta)
    if demo is None:
        return None
    actions = transitions.actions[demo]
    loc, log_std = dist_inputs[demo].chunk(2, -1)
    dist = distribution(torch.cat([loc, log_std.detach()], -1))
    low, high = torch.as_tensor(dist.low), torch.as_tensor(dist.high)
    half, middle = (high - low) / 2.0, (high + low) / 2.0
    bound = half * (1.0 - DISTILL_ACTION_MARGIN)
    inside = torch.clamp(actions.to(dist_inputs.dtype) - middle, -bound, bound) + middle
    return beta * (-dist.logp(inside)).mean()
