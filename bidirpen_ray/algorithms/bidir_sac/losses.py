"""SAC's losses with the §VI.E policy term (Haarnoja et al. 2018; docs/method.md §VI.E). Ray-free.

On a batch of replayed transitions (s, a, r', s', d), r' = r − ρ·p_t the reward shaped on the
EnvRunner ("adjusted reward" of §VI.E), γ^n the discount of an n-step transition:

* **critic target** ``y = r' + γ^n (1 − d) V'(s')`` with the soft value of the next state
  ``V'(s') = Σ_a' π(a'|s') (Q'(s', a') − α log π(a'|s'))`` (discrete) or
  ``Q'(s', a') − α log π(a'|s')``, a' ∼ π(·|s') (continuous); ``backup_entropy`` off drops the
  α log π part (RFCL's RLPD);
* **critic** per Q head: the importance-weighted Huber loss (δ = 1) of ``Q_i(s, a)`` against y
  (RLlib's SAC; RLPD's ensemble regresses with the squared error instead,
  :mod:`~bidirpen_ray.algorithms.bidir_rlpd.losses`);
* **actor** ``J_π = E_s Σ_a π(a|s) (α log π(a|s) − Q(s, a))`` (discrete, Q detached) or
  ``E_s [α log π(ã|s) − Q(s, ã)]``, ã ∼ π(·|s) reparameterised (continuous, the critic's
  parameters detached), plus §VI.E's ``ρ · E_π[P_total]``
  (:func:`discrete_policy_term`, :func:`continuous_policy_term`,
  :mod:`~bidirpen_ray.algorithms.bidir_sac.policy_penalty`);
* **temperature** ``−E_s[log α · (log π + H_target)]`` with log π the expected log-probability
  (discrete) or the sampled one (continuous).

RLPD (§VI.B) uses the same target, actor and temperature losses with its ensemble's Q; the
functions here are the one code path of both algorithms.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch.nn import functional

from bidirpen_ray.algorithms.bidir_sac.policy_penalty import (
    continuous_sac_policy_penalty,
    normalised_reference_and_tolerance,
    sac_policy_penalty,
)
from bidirpen_ray.specs import PenaltySpec


class Transitions(NamedTuple):
    """A batch of ``B`` replayed transitions, as the SAC and RLPD losses read them.

    Attributes:
        actions: ``[B]`` action ids (discrete) or ``[B, D]`` actions (continuous) taken.
        rewards: ``[B]`` shaped rewards r'.
        terminateds: ``[B]``, 1 where s' ended the episode by termination (no bootstrap).
        discount: γ^n, a float or ``[B]`` (n-step transitions).
        weights: ``[B]`` importance weights of the replay; None: uniform.
        is_reverse: ``[B]``, 1 for transitions of reverse-start episodes (§III.B).
        optimal_actions: ``[B, A]`` bool, A*_s (the discrete policy term's input).
        reference_action: ``[B, D]``, a* of s in env units (the continuous policy term's input).
        is_demo: ``[B]``, 1 for demonstration rows (RLPD's offline half).
    """

    actions: torch.Tensor
    rewards: torch.Tensor
    terminateds: torch.Tensor
    discount: torch.Tensor | float
    weights: torch.Tensor | None = None
    is_reverse: torch.Tensor | None = None
    optimal_actions: torch.Tensor | None = None
    reference_action: torch.Tensor | None = None
    is_demo: torch.Tensor | None = None


class DiscretePolicy(NamedTuple):
    """π(·|s) and π(·|s') of a categorical policy, each ``[B, A]``."""

    probs: torch.Tensor
    log_probs: torch.Tensor
    probs_next: torch.Tensor
    log_probs_next: torch.Tensor


class ContinuousPolicySample(NamedTuple):
    """What a continuous SAC step samples from π (the module draws, the loss reads).

    Attributes:
        log_prob: ``[B]`` log π(ã|s) of ã ∼ π(·|s), reparameterised (carries π's gradient).
        q: ``[B]`` Q(s, ã) with the critic's parameters detached (the actor's Q).
        log_prob_next: ``[B]`` log π(a'|s') of the next action the target Q' was read at.
    """

    log_prob: torch.Tensor
    q: torch.Tensor
    log_prob_next: torch.Tensor


class SACLosses(NamedTuple):
    """One SAC step's losses, each for its own optimizer, and the diagnostics RLlib logs.

    Attributes:
        critic: One loss per Q head (twin Q: two).
        actor: J_π (with the §VI.E policy term once :func:`with_policy_term` added it).
        temperature: α's loss.
        td_error: ``[B]``, mean over heads of ``|Q_i(s, a) − y|``.
        alpha: α = exp(log α).
    """

    critic: tuple[torch.Tensor, ...]
    actor: torch.Tensor
    temperature: torch.Tensor
    td_error: torch.Tensor
    alpha: torch.Tensor


def soft_next_value_discrete(
    next_q: torch.Tensor,
    probs_next: torch.Tensor,
    log_probs_next: torch.Tensor,
    alpha: torch.Tensor,
    *,
    backup_entropy: bool = True,
) -> torch.Tensor:
    """``Σ_a' π(a'|s') (Q'(s', a') − [α log π(a'|s')])``, ``[B]`` from ``[B, A]`` inputs; the
    bracket only with ``backup_entropy``; α enters detached."""
    soft = next_q - alpha.detach() * log_probs_next if backup_entropy else next_q
    return (probs_next * soft).sum(-1)


def soft_next_value_continuous(
    next_q: torch.Tensor,
    log_prob_next: torch.Tensor,
    alpha: torch.Tensor,
    *,
    backup_entropy: bool = True,
) -> torch.Tensor:
    """``Q'(s', a') − [α log π(a'|s')]`` for a' ∼ π(·|s'), ``[B]``; the bracket only with
    ``backup_entropy``; α enters detached."""
    return next_q - alpha.detach() * log_prob_next if backup_entropy else next_q


def bellman_target(transitions: Transitions, next_value: torch.Tensor) -> torch.Tensor:
    """``y = r' + γ^n (1 − d) V'(s')``, ``[B]``, detached (no gradient reaches the targets)."""
    not_done = 1.0 - transitions.terminateds.float()
    return (transitions.rewards + transitions.discount * (not_done * next_value)).detach()


def taken_action_values(q: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``Q(s, a_t)`` from ``Q(s, ·)``: ``[..., B, A]`` → ``[..., B]`` (leading head axes kept)."""
    index = actions.to(dtype=torch.int64).reshape(*([1] * (q.dim() - 2)), -1, 1)
    return q.gather(-1, index.expand(*q.shape[:-1], 1)).squeeze(-1)


def huber_critic_loss(
    q: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """``mean_B w · Huber_δ=1(Q(s, a), y)`` (RLlib's SAC critic loss)."""
    huber = functional.huber_loss(q, target, reduction="none", delta=1.0)
    return torch.mean(huber if weights is None else weights * huber)


def mean_td_error(q_heads: Sequence[torch.Tensor], target: torch.Tensor) -> torch.Tensor:
    """``mean_i |Q_i(s, a) − y|``, ``[B]`` (the heads summed in order, then averaged)."""
    error = torch.abs(q_heads[0] - target)
    for q in q_heads[1:]:
        error = error + torch.abs(q - target)
    return error if len(q_heads) == 1 else error * (1.0 / len(q_heads))


def discrete_actor_loss(
    probs: torch.Tensor, log_probs: torch.Tensor, q: torch.Tensor, alpha: torch.Tensor
) -> torch.Tensor:
    """``mean_B Σ_a π(a|s) (α log π(a|s) − Q(s, a))`` with Q and α detached, from ``[B, A]``."""
    return (probs * (alpha.detach() * log_probs - q.detach())).sum(-1).mean()


def continuous_actor_loss(
    log_prob: torch.Tensor, q: torch.Tensor, alpha: torch.Tensor
) -> torch.Tensor:
    """``mean_B [α log π(ã|s) − Q(s, ã)]`` with α detached; Q must carry the gradient of ã only
    (the critic's parameters detached by the module)."""
    return torch.mean(alpha.detach() * log_prob - q)


def expected_log_prob(probs: torch.Tensor, log_probs: torch.Tensor) -> torch.Tensor:
    """``Σ_a π(a|s) log π(a|s)`` (the negative entropy), ``[B]`` from ``[B, A]``."""
    return (probs * log_probs).sum(-1)


def temperature_loss(
    log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: torch.Tensor | float
) -> torch.Tensor:
    """``−mean_B log α · (log π + H_target)`` with log π detached: α rises while the policy's
    entropy is below the target, falls while it is above."""
    return -torch.mean(log_alpha * (log_prob.detach() + target_entropy))


def min_over_heads(q_heads: Sequence[torch.Tensor]) -> torch.Tensor:
    """The element-wise minimum of the Q heads (twin Q's pessimistic estimate)."""
    least = q_heads[0]
    for q in q_heads[1:]:
        least = torch.min(least, q)
    return least


def discrete_sac_losses(
    q_heads: Sequence[torch.Tensor],
    next_q_target: torch.Tensor,
    policy: DiscretePolicy,
    transitions: Transitions,
    log_alpha: torch.Tensor,
    target_entropy: torch.Tensor | float,
) -> SACLosses:
    """SAC's losses for categorical actions (module docstring).

    Args:
        q_heads: Q_i(s, ·) of every head, ``[B, A]`` each.
        next_q_target: The target's Q'(s', ·), ``[B, A]`` (twin Q: the minimum of both).
        policy: π(·|s) and π(·|s').
        transitions: The replayed batch.
        log_alpha: log α (the temperature's parameter).
        target_entropy: H_target.
    """
    alpha = torch.exp(log_alpha)
    next_value = soft_next_value_discrete(
        next_q_target, policy.probs_next, policy.log_probs_next, alpha
    )
    target = bellman_target(transitions, next_value)
    taken = [taken_action_values(q, transitions.actions) for q in q_heads]
    td_error = mean_td_error(taken, target)
    critic = tuple(huber_critic_loss(q, target, transitions.weights) for q in taken)
    actor = discrete_actor_loss(policy.probs, policy.log_probs, min_over_heads(q_heads), alpha)
    temperature = temperature_loss(
        log_alpha, expected_log_prob(policy.probs, policy.log_probs), target_entropy
    )
    return SACLosses(critic, actor, temperature, td_error, alpha)


def continuous_sac_losses(
    q_heads: Sequence[torch.Tensor],
    next_q_target: torch.Tensor,
    sample: ContinuousPolicySample,
    transitions: Transitions,
    log_alpha: torch.Tensor,
    target_entropy: torch.Tensor | float,
) -> SACLosses:
    """SAC's losses for a squashed-Gaussian policy (module docstring).

    Args:
        q_heads: Q_i(s, a) of every head at the replayed actions, ``[B]`` each.
        next_q_target: The target's Q'(s', a') at a' ∼ π(·|s'), ``[B]`` (twin Q: the minimum).
        sample: π's samples at s and s' and the actor's Q.
        transitions: The replayed batch.
        log_alpha: log α.
        target_entropy: H_target.
    """
    alpha = torch.exp(log_alpha)
    next_value = soft_next_value_continuous(next_q_target, sample.log_prob_next, alpha)
    target = bellman_target(transitions, next_value)
    td_error = mean_td_error(q_heads, target)
    critic = tuple(huber_critic_loss(q, target, transitions.weights) for q in q_heads)
    actor = continuous_actor_loss(sample.log_prob, sample.q, alpha)
    temperature = temperature_loss(log_alpha, sample.log_prob, target_entropy)
    return SACLosses(critic, actor, temperature, td_error, alpha)


def with_policy_term(losses: SACLosses, term: torch.Tensor | None) -> SACLosses:
    """``losses`` with §VI.E's policy term added to J_π (unchanged for None: term off)."""
    return losses if term is None else losses._replace(actor=losses.actor + term)


@dataclass(frozen=True)
class SquashedActionBox:
    """Where a squashed Gaussian's actions live, and how a* (env units) gets there.

    Attributes:
        low / high: The squashed space's bounds: ±1 when RLlib normalises actions (its
            default), else the env's own box.
        rescale: ``(env_low, env_high)`` when a* and the tolerance must be mapped from the env's
            box into ``[-1, 1]`` (normalised actions, a finite box other than ``[-1, 1]``);
            None: a* is already in the squashed space.
    """

    low: float | torch.Tensor
    high: float | torch.Tensor
    rescale: tuple[torch.Tensor, torch.Tensor] | None

    @classmethod
    def for_box(
        cls, env_low: np.ndarray, env_high: np.ndarray, *, normalised: bool
    ) -> SquashedActionBox:
        """The box of a Box action space with bounds ``env_low`` / ``env_high``."""
        low_t = torch.as_tensor(env_low, dtype=torch.float32)
        high_t = torch.as_tensor(env_high, dtype=torch.float32)
        if not normalised:
            return cls(low_t, high_t, None)
        finite = bool(torch.isfinite(low_t).all() and torch.isfinite(high_t).all())
        unit = bool((low_t == -1).all()) and bool((high_t == 1).all())
        return cls(-1.0, 1.0, (low_t, high_t) if finite and not unit else None)


def discrete_policy_term(
    probs: torch.Tensor, transitions: Transitions, penalty: PenaltySpec
) -> torch.Tensor:
    """``mean_B ρ · ω_D · ω_unused · C_unused · Σ_a π(a|s) 1(a ∉ A*_s)`` (§VI.E): the
    expected unused-action share of P_total under π(·|s) ``[B, A]``."""
    if transitions.optimal_actions is None or transitions.is_reverse is None:
        raise ValueError("the discrete policy term needs optimal_actions and is_reverse")
    per_state = sac_policy_penalty(
        probs, transitions.optimal_actions, transitions.is_reverse, penalty
    )
    return per_state.mean()


def continuous_policy_term(
    dist_inputs: torch.Tensor,
    transitions: Transitions,
    penalty: PenaltySpec,
    box: SquashedActionBox,
) -> torch.Tensor:
    """``mean_B ρ · ω_D · ω_unused · C_unused · P_π(‖a − a*‖_∞ > tol)`` (§VI.E) for the
    squashed Gaussian with inputs ``dist_inputs`` ``[B, 2D]`` (μ ‖ log σ), exact."""
    if transitions.reference_action is None or transitions.is_reverse is None:
        raise ValueError("the continuous policy term needs reference_action and is_reverse")
    reference = transitions.reference_action.to(dist_inputs.dtype)
    tol: float | torch.Tensor = penalty.action_tolerance
    if box.rescale is not None:
        reference, tol = normalised_reference_and_tolerance(
            reference, penalty.action_tolerance, *box.rescale
        )
    per_state = continuous_sac_policy_penalty(
        dist_inputs, reference, transitions.is_reverse, penalty, box.low, box.high, tol=tol
    )
    return per_state.mean()
