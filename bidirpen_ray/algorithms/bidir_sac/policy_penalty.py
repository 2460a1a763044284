"""The P_total term of SAC's policy objective (§VI.E), for discrete actions. Ray-free.

§VI.E minimises ``J_π(φ) = E_{s∼D} E_{a∼π_φ}[α log π_φ(a|s) − Q_θ(s, a) + P_total]``. Of the
per-step penalty ``p = ω_D · (ω_dev · d + ω_unused · u)`` (README "Method", penalty per step):

* the deviation ``d = ||φ(s_{t+1}) − φ(s*_{t+1})||`` depends on the *next* state, which π(·|s_t)
  does not choose -- under the expectation over a it is a constant of the policy (its expectation
  would need the dynamics; Q already carries it through r' = r − ρ·p), so it adds no gradient and
  is left out;
* the off-reference unused term ``u = C_unused · 1(a ∉ A*_s)`` depends on a, and its expectation
  under π is ``C_unused · Σ_a π(a|s) · 1(a ∉ A*_s)`` (:func:`~bidirpen_ray.penalties.
  expected_unused_action_off_reference`).

So the term added per state is ``ρ · ω_D · ω_unused · C_unused · Σ_a π(a|s) · 1(a ∉ A*_s)``,
D the transition's direction. ρ scales it as it scales the penalty in the reward, so the term
and Q are in the same units. The same cost also reaches π through Q (the reward r' holds
−ρ·p_t); the paper adds it to both places, and ``algorithm.sac.policy_penalty: false`` keeps only
the reward term. With ``unused_mode`` ``coverage`` (an episode-level count, not a function of
π(·|s)) or ``none`` there is no state-wise unused term and the policy term is 0.
"""

from __future__ import annotations

import torch

from bidirpen_ray import penalties
from bidirpen_ray.specs import PenaltySpec

#: ``penalty.unused_mode`` for which the policy term is defined (§VI.D: a ∉ A*).
POLICY_TERM_UNUSED_MODE = "off_reference"


def policy_penalty_is_active(penalty: PenaltySpec | None, enabled: bool) -> bool:
    """Whether the §VI.E policy term is non-zero for this penalty (None: off) and switch."""
    return bool(enabled and penalty is not None and penalty.unused_mode == POLICY_TERM_UNUSED_MODE)


def sac_policy_penalty(
    action_probs: torch.Tensor,
    optimal_mask: torch.Tensor,
    is_reverse: torch.Tensor,
    penalty: PenaltySpec,
) -> torch.Tensor:
    r"""ρ · ω_D · ω_unused · C_unused · Σ_a π(a|s) · 1(a ∉ A*_s) per state (§VI.E, §VI.D).

    Args:
        action_probs: π(·|s), ``[B, A]``; gradients flow back through it.
        optimal_mask: A*_s, ``[B, A]`` bool.
        is_reverse: ``[B]``, bool or float (1.0 = reverse transition): selects ω_R over ω_F.
        penalty: The experiment's :class:`~bidirpen_ray.specs.PenaltySpec` (``rho``,
            ``omega_f``, ``omega_r``, ``omega_dev``, ``omega_unused`` and ``c_unused`` are read).

    Returns:
        ``[B]`` policy penalty per state, in ``action_probs``' dtype.

    Example:
        >>> import torch
        >>> probs = torch.tensor([[0.5, 0.5], [1.0, 0.0]])
        >>> a_star = torch.tensor([[True, False], [False, True]])
        >>> from bidirpen_ray.specs import PenaltySpec
        >>> w = PenaltySpec(rho=0.1, omega_f=1.0, omega_r=0.5, omega_dev=0.7, omega_unused=0.3,
        ...     c_unused=2.0, norm="l2", threshold=None, reduce="sum",
        ...     unused_mode="off_reference", action_tolerance=0.1)
        >>> out = sac_policy_penalty(probs, a_star, torch.tensor([False, True]), w)
        >>> [round(x, 6) for x in out.tolist()]  # 0.1 · 1.0 · 0.3 · 1.0, 0.1 · 0.5 · 0.3 · 2.0
        [0.03, 0.03]
    """
    unused = penalties.expected_unused_action_off_reference(
        action_probs, optimal_mask, c_unused=penalty.c_unused
    )
    # P_D = ω_dev · 0 + ω_unused · E_π[u]: the deviation share is constant in π (module docstring).
    p_direction = penalties.direction_penalty(
        torch.zeros_like(unused),
        unused,
        omega_dev=penalty.omega_dev,
        omega_unused=penalty.omega_unused,
    )
    p_total = penalties.bidirectional_total(
        p_direction,
        is_reverse.to(device=unused.device).bool(),
        omega_f=penalty.omega_f,
        omega_r=penalty.omega_r,
    )
    return penalty.rho * p_total
