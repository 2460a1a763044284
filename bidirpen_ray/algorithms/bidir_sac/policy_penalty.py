"""The P_total term of SAC's policy objective (§VI.E), discrete and continuous actions. Ray-free.

§VI.E minimises ``J_π(φ) = E_{s∼D} E_{a∼π_φ}[α log π_φ(a|s) − Q_θ(s, a) + P_total]``. Of the
per-step penalty ``p = ω_D · (ω_dev · d + ω_unused · u)`` (docs/method.md,
"Per-step shares and the adjusted reward"):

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
the reward term.

Continuous actions (tanh-squashed Gaussian π, ManiSkill): "a ∉ A*_s" is ``‖a − a*‖_∞ > tol``
(docs/method.md "SAC"), and the term uses its exact probability under π rather than a
Monte-Carlo surrogate: tanh is monotone per dimension, so the tol-box around a* maps to a box
``[u_lo, u_hi]`` before squashing, and for the diagonal Gaussian ``N(μ, σ²)``
``P_π(‖a − a*‖_∞ ≤ tol) = Π_d [Φ((u_hi,d − μ_d)/σ_d) − Φ((u_lo,d − μ_d)/σ_d)]``, smooth in μ and σ
(:func:`squashed_gaussian_off_box_probability`). The term per state is then
``ρ · ω_D · ω_unused · C_unused · (1 − P_in)``. A box edge on the action bound counts as open
(the squash clips samples onto the bound).

With ``unused_mode`` ``coverage`` (an episode-level count, not a function of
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
    return _weighted_unused_term(unused, is_reverse, penalty)


def _weighted_unused_term(
    unused: torch.Tensor, is_reverse: torch.Tensor, penalty: PenaltySpec
) -> torch.Tensor:
    """ρ · P_total with P_D = ω_dev · 0 + ω_unused · E_π[u]: the deviation share is constant in
    π (module docstring)."""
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


#: RLlib's clip of the squashed Gaussian's log σ (``MIN_LOG_NN_OUTPUT``, ``MAX_LOG_NN_OUTPUT`` in
#: ``ray.rllib.utils.numpy``), repeated so this module stays Ray-free.
LOG_STD_RANGE = (-5.0, 2.0)
#: atanh's argument is kept inside (−1, 1) by this margin (finite box edges, finite gradients).
_EDGE = 1e-6


def squashed_gaussian_off_box_probability(
    dist_inputs: torch.Tensor,
    reference_action: torch.Tensor,
    tol: float | torch.Tensor,
    low: float | torch.Tensor = -1.0,
    high: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    r"""P_π(‖a − a*‖_∞ > tol) for π = tanh-squashed diagonal Gaussian (RLlib's
    ``TorchSquashedGaussian``), exact (module docstring).

    Args:
        dist_inputs: ``[B, 2D]``: μ ‖ log σ before squashing (log σ clipped as RLlib clips it).
        reference_action: a*, ``[B, D]``, in the squashed space ``[low, high]``.
        tol: half-width of the box, ≥ 0: a scalar or one per action dimension (``[D]``).
        low / high: the squashed space's bounds (scalars or ``[D]``).

    Returns:
        ``[B]`` probabilities; differentiable in ``dist_inputs``.

    Example:
        >>> import torch
        >>> out = squashed_gaussian_off_box_probability(
        ...     torch.tensor([[0.0, 0.0]]), torch.tensor([[0.0]]), tol=0.5)
        >>> round(out.item(), 4)  # P(|tanh(z)| > 0.5), z ~ N(0, 1): P(|z| > atanh 0.5)
        0.5839
    """
    loc, log_std = dist_inputs.chunk(2, dim=-1)
    tol = torch.as_tensor(tol, dtype=loc.dtype, device=loc.device)
    if bool((tol < 0).any()):
        raise ValueError(f"tol must be >= 0, got {tol.tolist()}")
    std = log_std.clamp(*LOG_STD_RANGE).exp()
    low_t = torch.as_tensor(low, dtype=loc.dtype, device=loc.device)
    high_t = torch.as_tensor(high, dtype=loc.dtype, device=loc.device)
    a_star = reference_action.to(loc.dtype)
    lo, hi = torch.maximum(a_star - tol, low_t), torch.minimum(a_star + tol, high_t)

    def pre_squash(x: torch.Tensor) -> torch.Tensor:
        unit = (x - low_t) / (high_t - low_t) * 2.0 - 1.0
        return torch.atanh(unit.clamp(-1.0 + _EDGE, 1.0 - _EDGE))

    cdf_hi = torch.special.ndtr((pre_squash(hi) - loc) / std)
    cdf_lo = torch.special.ndtr((pre_squash(lo) - loc) / std)
    cdf_hi = torch.where(hi >= high_t, torch.ones_like(cdf_hi), cdf_hi)
    cdf_lo = torch.where(lo <= low_t, torch.zeros_like(cdf_lo), cdf_lo)
    inside = (cdf_hi - cdf_lo).clamp_min(0.0).prod(dim=-1)
    return 1.0 - inside


def normalised_reference_and_tolerance(
    reference_action: torch.Tensor, tol: float, env_low: torch.Tensor, env_high: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """a* and the tolerance box, from the env's action box into RLlib's normalised ``[-1, 1]``.

    The box ``‖a − a*‖_∞ ≤ tol`` is in env units; dimension d of the normalised space is the
    env's stretched by ``2 / (high_d − low_d)``, so the tolerance becomes one half-width per
    dimension (``[D]``), and the off-box probability is the same in both spaces.
    """
    span = (env_high - env_low).to(reference_action)
    reference = (reference_action - env_low.to(reference_action)) / span * 2.0 - 1.0
    return reference, tol * 2.0 / span


def continuous_sac_policy_penalty(
    dist_inputs: torch.Tensor,
    reference_action: torch.Tensor,
    is_reverse: torch.Tensor,
    penalty: PenaltySpec,
    low: float | torch.Tensor = -1.0,
    high: float | torch.Tensor = 1.0,
    tol: float | torch.Tensor | None = None,
) -> torch.Tensor:
    r"""ρ · ω_D · ω_unused · C_unused · P_π(‖a − a*‖_∞ > tol) per state (§VI.E, §VI.D);
    ``tol`` defaults to ``penalty.action_tolerance`` (pass the per-dimension tolerance of
    :func:`normalised_reference_and_tolerance` for normalised actions). Shapes as in
    :func:`squashed_gaussian_off_box_probability`; returns ``[B]``."""
    box = penalty.action_tolerance if tol is None else tol
    off = squashed_gaussian_off_box_probability(dist_inputs, reference_action, box, low, high)
    return _weighted_unused_term(penalty.c_unused * off, is_reverse, penalty)
