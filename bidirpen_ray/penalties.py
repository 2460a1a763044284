"""The paper's penalty equations as pure functions (§III.B–D, §VI.D, §VI.E; docs/method.md,
"Penalties").

Each function computes in one array backend, the one its callers hold:

* **numpy: what is computed from sampled data.** The learner connector shapes whole sampled
  episodes with the batched functions, and the env wrapper shapes one step at a time with their
  one-step forms (both through :mod:`bidirpen_ray.penalty_inputs`; docs/method.md, "Where the
  penalty is computed"). Their inputs are env infos, numpy already.
* **torch: the learner's differentiable terms.** SAC's §VI.E policy term (the expected unused
  term under π, weighted per direction) and Diffusion Policy's smooth off-reference term on the
  denoised chunk (§VI.C) need autograd. A numpy argument is taken with ``torch.as_tensor`` (onto
  the first argument's device); the results are tensors.

Shapes follow one convention: ``B`` episodes (batch), ``T`` time steps, trailing feature dims
``...``. Per-step terms are ``[B, T]``, per-episode terms ``[B]``. A boolean ``mask`` of shape
``[B, T]`` marks the valid steps of padded batches (``True`` = valid); invalid steps contribute
nothing.

How the pieces fit (docs/method.md, "Penalties")::

    d_t   = deviation_per_step(s, s*)                       # ||φ(s_t) − φ(s*_t)||²    §III.B
    u_t   = unused_action_off_reference_*(a, A* | a*)       # C_unused · 1(a_t ∉ A*_t)  §VI.D
    C     = unused_action_coverage(a, |A|)                  # C_unused · #unused        §III.D
    p_t   = per_step_shares(d, u, C, is_reverse, mask)      # Σ_t p_t = P per episode   §III.C
    r'_t  = adjusted_rewards(r, p, rho=ρ)                   # r_t − ρ·p_t               §III.B

    E_π u = expected_unused_action_off_reference(π, A*)     # Σ_a π(a|s) u(a), SAC's J_π §VI.E
    P_D   = direction_penalty(P_dev, P_unused)              # ω_dev·P_dev + ω_unused·P_unused
    P     = bidirectional_total(P_D, is_reverse)            # ω_F·P_F or ω_R·P_R        §III.C

The β·KL(π_θ ‖ π_target) term of the §III.B objective is the PPO family's, from the action
distributions' own KL (docs/method.md, "KL and Lagrangian baselines for PPO").
"""

from __future__ import annotations

import math
from typing import Literal, Protocol, get_args

import numpy as np
import torch

__all__ = [
    "Norm",
    "Reduce",
    "StepWeights",
    "TensorLike",
    "adjusted_rewards",
    "bidirectional_total",
    "deviation_per_step",
    "direction_penalty",
    "episode_deviation",
    "expected_unused_action_off_reference",
    "per_step_shares",
    "smooth_unused_action_off_reference_continuous",
    "step_adjusted_reward",
    "step_deviation",
    "step_penalty",
    "step_unused_off_reference",
    "step_unused_off_reference_continuous",
    "unused_action_coverage",
    "unused_action_off_reference_continuous",
    "unused_action_off_reference_discrete",
]

#: Deviation norm: ``squared`` = ||·||² (§III.B), ``l2`` = ||·||₂ (§VI.D).
Norm = Literal["squared", "l2"]
#: Episode reduction of per-step deviations: ``sum`` (§III.B) or ``mean`` (§VI.C).
Reduce = Literal["sum", "mean"]

#: An array argument of the learner's terms: a tensor, or a numpy array taken as one.
TensorLike = torch.Tensor | np.ndarray
#: Any array argument (only ``.shape`` is read by the shared checks).
_Shaped = np.ndarray | torch.Tensor


# --------------------------------------------------------------------------------------------
# Argument checks, shared by both backends (they read only shapes and Python numbers).
# --------------------------------------------------------------------------------------------


def _nonneg(name: str, value: object) -> float:
    """``value`` as a float, or ``ValueError`` if it is not a finite number >= 0."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a real number >= 0, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


def _check_literal(name: str, value: object, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(map(repr, allowed))}")


def _shape(x: _Shaped) -> tuple[int, ...]:
    return tuple(int(n) for n in x.shape)


def _check_same_shape(name_a: str, a: _Shaped, name_b: str, b: _Shaped) -> None:
    if _shape(a) != _shape(b):
        raise ValueError(
            f"{name_a} and {name_b} must have the same shape, "
            f"got {name_a} {_shape(a)} and {name_b} {_shape(b)}"
        )


def _check_ndim(name: str, x: _Shaped, expected: str, ok: bool) -> None:
    if not ok:
        raise ValueError(f"{name} must have shape {expected}, got {_shape(x)}")


# --------------------------------------------------------------------------------------------
# numpy helpers
# --------------------------------------------------------------------------------------------


def _check_array(name: str, x: object) -> None:
    if not isinstance(x, np.ndarray):
        raise ValueError(
            f"{name} must be a numpy array, got {type(x).__name__} (the sampled-data functions "
            "are numpy; convert a tensor with .detach().cpu().numpy())"
        )


def _float(x: np.ndarray) -> np.ndarray:
    """``x`` if floating point, else cast to float64."""
    if np.issubdtype(x.dtype, np.floating):
        return x
    return x.astype(np.float64)


def _mask(mask: np.ndarray | None, bt: tuple[int, int]) -> np.ndarray | None:
    """The validated ``[B, T]`` boolean mask, or ``None``."""
    if mask is None:
        return None
    _check_array("mask", mask)
    if _shape(mask) != bt:
        raise ValueError(f"mask must have shape [B, T] = {bt}, got {_shape(mask)}")
    if mask.dtype != np.bool_:
        raise ValueError(f"mask must be boolean (True = valid step), got dtype {mask.dtype}")
    return mask


def _check_action_range(actions: np.ndarray, num_actions: int, valid: np.ndarray | None) -> None:
    """``ValueError`` naming the first valid step whose action id is outside [0, num_actions)."""
    bad = (actions < 0) | (actions >= num_actions)
    if valid is not None:
        bad = bad & valid
    if bool(bad.any()):
        b, t = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"action ids must lie in [0, {num_actions - 1}] (num_actions={num_actions}), "
            f"got {int(actions[b, t])} at episode {b}, step {t}"
        )


def _check_discrete_actions(actions: np.ndarray) -> None:
    _check_ndim("actions", actions, "[B, T] (integer action ids)", actions.ndim == 2)
    if np.issubdtype(actions.dtype, np.floating):
        raise ValueError(
            "actions are floating point; unused-action coverage is only defined for discrete "
            "action sets (integer action ids). For continuous actions use "
            "unused_action_off_reference_continuous (unused-action mode 'off_reference')."
        )
    if not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(f"actions must be integer action ids, got dtype {actions.dtype}")


# --------------------------------------------------------------------------------------------
# Deviation penalty (§III.B, §III.C, §VI.D) -- numpy
# --------------------------------------------------------------------------------------------


def deviation_per_step(
    states: np.ndarray,
    reference: np.ndarray,
    *,
    norm: Norm = "squared",
    threshold: float | None = None,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    r"""Per-step deviation d_t of the actual from the reference trajectory (§III.B, §VI.D).

    ``norm="squared"`` gives the paper's deviation penalty P_deviation = ||τ_optimal − τ_actual||²
    (§III.B; P_F / P_R in §III.C) per step, ``d_t = ||φ(s_t) − φ(s*_t)||²``; ``norm="l2"``
    gives the §VI.D variant ``d_t = ||φ(s_t) − φ(s*_t)||₂``. With a threshold h (§VI.D,
    "deviation_threshold" in the §III.E pseudo code) the step counts only when the states are
    more than h apart: ``d_t · 1(||φ(s_t) − φ(s*_t)||₂ > h)`` — the indicator always uses the
    L2 distance, whatever ``norm`` is, so h is in the units of φ. The episode's P_dev is
    :func:`episode_deviation` of the result.

    Args:
        states: φ(s_t), the deviation features of the actual trajectory, ``[B, T, F...]``;
            all trailing dims are flattened into one feature vector per step.
        reference: φ(s*_t), the time-aligned reference ("optimal") trajectory, same shape.
        norm: ``"squared"`` (§III.B) or ``"l2"`` (§VI.D).
        threshold: h >= 0, or ``None`` for no threshold.
        mask: ``[B, T]`` bool, True on valid steps; invalid steps give 0.

    Returns:
        d, ``[B, T]``, in the dtype of ``states`` if floating, else float64.

    Raises:
        ValueError: shapes differ, fewer than 3 dims, unknown ``norm``, negative threshold,
            or a malformed mask.

    Example:
        The paper's grid example (§III.D): three steps one cell off the diagonal.

        >>> import numpy as np
        >>> actual = np.array([[[1, 1], [2, 1], [3, 2], [4, 3], [5, 5]]])
        >>> optimal = np.array([[[1, 1], [2, 2], [3, 3], [4, 4], [5, 5]]])
        >>> deviation_per_step(actual, optimal).tolist()
        [[0.0, 1.0, 1.0, 1.0, 0.0]]
        >>> deviation_per_step(actual, optimal, threshold=1.0).tolist()  # 1 is not > 1
        [[0.0, 0.0, 0.0, 0.0, 0.0]]
    """
    _check_array("states", states)
    _check_array("reference", reference)
    _check_same_shape("states", states, "reference", reference)
    _check_ndim("states", states, "[B, T, F...] (at least 3 dims)", states.ndim >= 3)
    _check_literal("norm", norm, get_args(Norm))
    h = None if threshold is None else _nonneg("threshold", threshold)
    B, T = _shape(states)[:2]
    valid = _mask(mask, (B, T))

    s = _float(states)
    s_ref = reference.astype(s.dtype, copy=False)
    n_features = math.prod(_shape(states)[2:])
    diff = (s - s_ref).reshape(B, T, n_features)
    sq = (diff * diff).sum(-1)
    l2 = np.sqrt(sq)
    d = sq if norm == "squared" else l2
    if h is not None:
        d = np.where(l2 > h, d, 0.0)
    if valid is not None:
        d = np.where(valid, d, 0.0)
    return d


def episode_deviation(
    per_step: np.ndarray, *, reduce: Reduce = "sum", mask: np.ndarray | None = None
) -> np.ndarray:
    r"""Episode deviation penalty P_dev = Σ_t d_t (§III.B) or its mean over valid steps (§VI.C).

    Args:
        per_step: d_t, ``[B, T]`` (e.g. from :func:`deviation_per_step`).
        reduce: ``"sum"`` (the paper's P_dev, §III.D) or ``"mean"`` (over valid steps).
        mask: ``[B, T]`` bool, True on valid steps. An episode without valid steps gives 0
            (not NaN) under both reductions.

    Returns:
        P_dev, ``[B]``, in the floating dtype of ``per_step``.

    Raises:
        ValueError: ``per_step`` is not 2-D, unknown ``reduce``, or a malformed mask.

    Example:
        >>> import numpy as np
        >>> d = np.array([[0.0, 1.0, 1.0, 1.0, 0.0], [4.0, 2.0, 0.0, 0.0, 0.0]])
        >>> episode_deviation(d).tolist()
        [3.0, 6.0]
        >>> valid = np.array([[True] * 5, [True, True, False, False, False]])
        >>> episode_deviation(d, reduce="mean", mask=valid).tolist()
        [0.6, 3.0]
    """
    _check_array("per_step", per_step)
    _check_ndim("per_step", per_step, "[B, T]", per_step.ndim == 2)
    _check_literal("reduce", reduce, get_args(Reduce))
    B, T = _shape(per_step)
    valid = _mask(mask, (B, T))
    x = _float(per_step)
    if valid is not None:
        x = np.where(valid, x, 0.0)
    total = x.sum(-1)
    if reduce == "sum":
        return total
    if valid is None:
        return total / max(T, 1)
    count = valid.sum(-1).astype(total.dtype, copy=False)
    return total / np.where(count > 0, count, 1.0)


# --------------------------------------------------------------------------------------------
# Unused-action penalty (§III.B, §III.D, §VI.D) -- numpy
# --------------------------------------------------------------------------------------------


def unused_action_coverage(
    actions: np.ndarray,
    num_actions: int,
    *,
    c_unused: float,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    r"""Coverage form of the unused-action penalty: C_unused × #actions never taken (§III.D).

    This is the reading of P_unused(τ_c) = Unused(τ_c) × C_unused (§III.B) that the numerical
    example uses: at the end of an episode, every action of the discrete action set
    {0, …, num_actions − 1} that was not taken at any valid step costs C_unused. It is an
    episode-level term; :func:`per_step_shares` puts it on the episode's last valid step.

    Args:
        actions: a_t, integer action ids, ``[B, T]``.
        num_actions: |A|, the size of the discrete action set (>= 1).
        c_unused: C_unused >= 0, the cost per unused action (C_unused,F / C_unused,R of §III.C:
            call once per direction with its constant).
        mask: ``[B, T]`` bool, True on valid steps; only valid steps count as "taken", and
            action ids of invalid (padding) steps are not checked.

    Returns:
        P_unused, ``[B]``, float64. An episode with no valid step has all ``num_actions``
        actions unused.

    Raises:
        ValueError: floating-point actions (coverage is undefined for continuous action
            spaces; use :func:`unused_action_off_reference_continuous`), non-integer dtype,
            an action id outside [0, num_actions), ``num_actions`` < 1, or ``c_unused`` < 0.

    Example:
        Four actions {0: up, 1: down, 2: left, 3: right}; the episode used only down and right.

        >>> import numpy as np
        >>> unused_action_coverage(np.array([[1, 1, 3, 1, 3]]), 4, c_unused=5.0).tolist()
        [10.0]
    """
    _check_array("actions", actions)
    _check_discrete_actions(actions)
    if isinstance(num_actions, bool) or not isinstance(num_actions, int | np.integer):
        raise ValueError(f"num_actions must be an integer >= 1, got {num_actions!r}")
    if num_actions < 1:
        raise ValueError(f"num_actions must be an integer >= 1, got {num_actions!r}")
    c = _nonneg("c_unused", c_unused)
    B, T = _shape(actions)
    valid = _mask(mask, (B, T))
    _check_action_range(actions, int(num_actions), valid)

    rows = np.broadcast_to(np.arange(B)[:, None], (B, T))
    a = actions.astype(np.intp, copy=False)
    used = np.zeros((B, int(num_actions)), dtype=np.bool_)
    # Scatter "taken" flags; only valid steps, so padding ids never count as taken.
    if valid is None:
        used[rows, a] = True
    else:
        used[rows[valid], a[valid]] = True
    n_unused = num_actions - used.sum(-1)
    return _float(n_unused) * c


def unused_action_off_reference_discrete(
    actions: np.ndarray,
    optimal_mask: np.ndarray,
    *,
    c_unused: float,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    r"""Per-step unused-action penalty C_unused · 1(a_t ∉ A*_t), discrete actions (§VI.D).

    A*_t is the set of optimal actions at s_t (on the grid maze: the moves that keep a shortest
    path, found by BFS). A step whose A*_t is empty is penalised for any action; mask such
    steps out if that is not wanted.

    Args:
        actions: a_t, integer action ids, ``[B, T]``.
        optimal_mask: ``[B, T, A]`` bool, ``optimal_mask[b, t, a]`` = a ∈ A*_t.
        c_unused: C_unused >= 0 (C_p in §VI.D).
        mask: ``[B, T]`` bool, True on valid steps; invalid steps give 0 and their action ids
            are not checked.

    Returns:
        u, ``[B, T]``, float64.

    Raises:
        ValueError: shapes disagree, floating-point or non-integer actions, a non-boolean
            ``optimal_mask``, an action id outside [0, A), or ``c_unused`` < 0.

    Example:
        >>> import numpy as np
        >>> a_star = np.array([[[True, False, False], [False, True, True]]])
        >>> unused_action_off_reference_discrete(np.array([[1, 2]]), a_star, c_unused=2.0).tolist()
        [[2.0, 0.0]]
    """
    _check_array("actions", actions)
    _check_array("optimal_mask", optimal_mask)
    _check_discrete_actions(actions)
    opt = optimal_mask
    _check_ndim("optimal_mask", opt, "[B, T, A]", opt.ndim == 3)
    if _shape(opt)[:2] != _shape(actions):
        raise ValueError(
            "optimal_mask must have shape [B, T, A] with [B, T] = actions.shape, "
            f"got optimal_mask {_shape(opt)} and actions {_shape(actions)}"
        )
    if opt.dtype != np.bool_:
        raise ValueError(f"optimal_mask must be boolean, got dtype {opt.dtype}")
    c = _nonneg("c_unused", c_unused)
    B, T = _shape(actions)
    n_act = _shape(opt)[2]
    valid = _mask(mask, (B, T))
    _check_action_range(actions, n_act, valid)
    if n_act == 0:  # then no step is valid (else the range check above would have failed)
        return np.zeros((B, T))

    a = actions.astype(np.intp, copy=False)
    if valid is not None:
        a = np.where(valid, a, 0)  # padding may hold any id; it is masked out below
    off = ~np.take_along_axis(opt, a[..., None], axis=-1)[..., 0]
    if valid is not None:
        off = off & valid
    return off.astype(np.float64) * c


def _check_off_reference_continuous(
    actions: _Shaped, reference_actions: _Shaped, c_unused: float, tol: float
) -> tuple[float, float]:
    """The shared shape and scalar checks of the continuous off-reference terms (C, tol)."""
    _check_same_shape("actions", actions, "reference_actions", reference_actions)
    _check_ndim("actions", actions, "[B, T, D...] (at least 3 dims)", actions.ndim >= 3)
    return _nonneg("c_unused", c_unused), _nonneg("tol", tol)


def unused_action_off_reference_continuous(
    actions: np.ndarray,
    reference_actions: np.ndarray,
    *,
    c_unused: float,
    tol: float,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    r"""Per-step unused-action penalty for continuous actions: C_unused · 1(||a_t − a*_t||_∞ > tol).

    The continuous reading of "a_t ∉ A*" (§VI.D): A*_t is the tol-box around the reference
    action a*_t. :func:`smooth_unused_action_off_reference_continuous` is its differentiable
    surrogate.

    Args:
        actions: a_t, ``[B, T, D...]`` (trailing dims flattened).
        reference_actions: a*_t, same shape.
        c_unused: C_unused >= 0 (C_p in §VI.D).
        tol: the box half-width, >= 0.
        mask: ``[B, T]`` bool, True on valid steps; invalid steps give 0.

    Returns:
        u, ``[B, T]``, in the floating dtype of ``actions`` (float64 if integer).

    Raises:
        ValueError: shapes differ, fewer than 3 dims, negative ``c_unused`` or ``tol``, or a
            malformed mask.

    Example:
        >>> import numpy as np
        >>> a = np.array([[[0.0, 0.5], [0.0, 0.05]]])
        >>> a_ref = np.zeros((1, 2, 2))
        >>> unused_action_off_reference_continuous(a, a_ref, c_unused=1.0, tol=0.1).tolist()
        [[1.0, 0.0]]
    """
    _check_array("actions", actions)
    _check_array("reference_actions", reference_actions)
    c, eps = _check_off_reference_continuous(actions, reference_actions, c_unused, tol)
    B, T = _shape(actions)[:2]
    valid = _mask(mask, (B, T))

    a = _float(actions)
    a_ref = reference_actions.astype(a.dtype, copy=False)
    n_dims = math.prod(_shape(actions)[2:])
    if n_dims == 0:
        return np.zeros((B, T), dtype=a.dtype)
    dist = np.amax(abs(a - a_ref).reshape(B, T, n_dims), axis=-1)
    off = dist > eps
    if valid is not None:
        off = off & valid
    return off.astype(a.dtype) * c


# --------------------------------------------------------------------------------------------
# Per-step shares (§III.B–C) and reward shaping (§III.B objective) -- numpy
# --------------------------------------------------------------------------------------------


def _valid_steps(lengths_or_mask: np.ndarray, bt: tuple[int, int]) -> np.ndarray:
    """``[B, T]`` bool valid-step mask from episode lengths ``[B]`` or a ``[B, T]`` mask."""
    _check_array("lengths_or_mask", lengths_or_mask)
    x = lengths_or_mask
    B, T = bt
    if x.dtype == np.bool_:
        if _shape(x) != bt:
            raise ValueError(f"lengths_or_mask as a mask must have shape {bt}, got {_shape(x)}")
        return x
    if not np.issubdtype(x.dtype, np.integer):
        raise ValueError(
            "lengths_or_mask must be integer episode lengths [B] or a boolean mask [B, T], "
            f"got dtype {x.dtype}"
        )
    if _shape(x) != (B,):
        raise ValueError(f"lengths_or_mask as lengths must have shape ({B},), got {_shape(x)}")
    if bool(((x < 0) | (x > T)).any()):
        raise ValueError(f"episode lengths must lie in [0, T={T}], got {x.tolist()}")
    return np.arange(T)[None, :] < x[:, None]


def _check_is_reverse(
    is_reverse: _Shaped, is_bool: bool, B: int, name: str, of_shape: tuple[int, ...]
) -> None:
    """``is_reverse`` is ``[B]`` (B of the array ``name``) and boolean (``is_bool``)."""
    if _shape(is_reverse) != (B,):
        raise ValueError(
            f"is_reverse must have shape [B] = ({B},) to match {name} {of_shape}, "
            f"got {_shape(is_reverse)}"
        )
    if not is_bool:
        raise ValueError(f"is_reverse must be boolean, got dtype {is_reverse.dtype}")


def per_step_shares(
    dev_per_step: np.ndarray,
    unused_per_step: np.ndarray | None,
    coverage_per_episode: np.ndarray | None,
    is_reverse: np.ndarray,
    lengths_or_mask: np.ndarray,
    *,
    omega_dev: float,
    omega_unused: float,
    omega_f: float,
    omega_r: float,
    dev_reduce: Reduce = "sum",
) -> np.ndarray:
    r"""Per-step penalty shares p_t with Σ_t p_t = the episode's P_total (§III.B–C;
    docs/method.md, "Per-step shares and the adjusted reward").

    The §III.B objective subtracts ρ · P(τ_c) inside Σ_t; to shape rewards step by step the
    episode penalty is split into per-step shares. For an episode of direction D ∈ {F, R}::

        p_t = ω_D · (ω_dev · d_t + ω_unused · (u_t + 1(t = t_last) · C))

    where d_t is the per-step deviation (divided by the number of valid steps n when
    ``dev_reduce="mean"``), u_t the per-step off-reference unused-action penalty, C the
    episode-level coverage penalty and t_last the episode's last valid step. Hence
    Σ_t p_t = ω_D · (ω_dev · P_D^dev + ω_unused · P_D^unused), the episode's share of
    P_total = ω_F · P_F + ω_R · P_R (§III.C; an episode has one direction). Invalid steps get 0.

    Args:
        dev_per_step: d_t, ``[B, T]`` (from :func:`deviation_per_step`).
        unused_per_step: u_t, ``[B, T]`` (from ``unused_action_off_reference_*``), or ``None``
            for 0.
        coverage_per_episode: C, ``[B]`` (from :func:`unused_action_coverage`), or ``None`` for
            0. Both unused terms may be given; they add up.
        is_reverse: ``[B]`` bool, True for reverse-curriculum episodes.
        lengths_or_mask: either integer episode lengths ``[B]`` (valid steps are
            ``t < length``) or a ``[B, T]`` bool mask of valid steps.
        omega_dev: ω_dev >= 0.
        omega_unused: ω_unused >= 0.
        omega_f: ω_F >= 0.
        omega_r: ω_R >= 0.
        dev_reduce: how P_dev was reduced over the episode, ``"sum"`` (§III.B) or ``"mean"``
            (§VI.C); it must match :func:`episode_deviation`'s ``reduce`` for the sums to agree.

    Returns:
        p, ``[B, T]``, in the floating dtype of ``dev_per_step``.

    Raises:
        ValueError: shapes disagree, bad lengths/mask, negative weights, unknown
            ``dev_reduce``, or a non-zero coverage penalty on an episode without valid steps
            (it would have no step to land on).

    Example:
        Two forward steps with d = [1, 1] and a coverage penalty of 10 (ω_F = 1):

        >>> import numpy as np
        >>> p = per_step_shares(
        ...     np.array([[1.0, 1.0, 0.0]]), None, np.array([10.0]), np.array([False]),
        ...     np.array([2]), omega_dev=0.7, omega_unused=0.3, omega_f=1.0, omega_r=1.0)
        >>> [round(x, 6) for x in p[0].tolist()]
        [0.7, 3.7, 0.0]
    """
    _check_array("dev_per_step", dev_per_step)
    _check_ndim("dev_per_step", dev_per_step, "[B, T]", dev_per_step.ndim == 2)
    _check_literal("dev_reduce", dev_reduce, get_args(Reduce))
    w_dev = _nonneg("omega_dev", omega_dev)
    w_unused = _nonneg("omega_unused", omega_unused)
    B, T = _shape(dev_per_step)
    dev = _float(dev_per_step)
    valid = _valid_steps(lengths_or_mask, (B, T))

    dev = np.where(valid, dev, 0.0)
    if dev_reduce == "mean":
        count = valid.sum(-1).astype(dev.dtype, copy=False)
        dev = dev / np.where(count > 0, count, 1.0)[:, None]
    unused = np.zeros((B, T), dtype=dev.dtype)
    if unused_per_step is not None:
        _check_array("unused_per_step", unused_per_step)
        _check_same_shape("unused_per_step", unused_per_step, "dev_per_step", dev_per_step)
        unused = np.where(valid, unused_per_step.astype(dev.dtype, copy=False), 0.0)
    if coverage_per_episode is not None:
        _check_array("coverage_per_episode", coverage_per_episode)
        if _shape(coverage_per_episode) != (B,):
            raise ValueError(
                f"coverage_per_episode must have shape [B] = ({B},), "
                f"got {_shape(coverage_per_episode)}"
            )
        cov = coverage_per_episode.astype(dev.dtype, copy=False)
        has_valid = valid.any(-1)
        lost = (~has_valid) & (cov != 0)
        if bool(lost.any()):
            raise ValueError(
                "coverage_per_episode is non-zero for episode(s) without valid steps "
                f"{np.flatnonzero(lost).tolist()}: there is no last step to put it on"
            )
        if T > 0:
            t_idx = np.arange(T)[None, :]
            last = np.amax(np.where(valid, t_idx, -1), axis=-1)  # -1: no valid step
            on_last = (t_idx == last[:, None]) & valid
            unused = unused + np.where(on_last, cov[:, None], 0.0)

    per_step = w_dev * dev + w_unused * unused
    _check_array("is_reverse", is_reverse)
    _check_is_reverse(is_reverse, is_reverse.dtype == np.bool_, B, "dev_per_step", _shape(per_step))
    w_f = _nonneg("omega_f", omega_f)
    w_r = _nonneg("omega_r", omega_r)
    return np.where(is_reverse[:, None], w_r * per_step, w_f * per_step)


def adjusted_rewards(
    rewards: np.ndarray, per_step_penalty: np.ndarray, *, rho: float
) -> np.ndarray:
    r"""Shaped rewards r'_t = r_t − ρ · p_t (§III.B objective, §IV "Adjusted Reward").

    Args:
        rewards: r_t, any shape (``[B, T]`` typically).
        per_step_penalty: p_t, same shape (from :func:`per_step_shares`).
        rho: ρ >= 0, the penalty weight; ρ = 0 is the "penalty: off" configuration.

    Returns:
        r', the shape of ``rewards``, in its floating dtype.

    Raises:
        ValueError: shapes differ or ρ < 0.

    Example:
        >>> import numpy as np
        >>> adjusted_rewards(np.array([[0.0, 1.0]]), np.array([[0.5, 2.0]]), rho=0.1).tolist()
        [[-0.05, 0.8]]
    """
    _check_array("rewards", rewards)
    _check_array("per_step_penalty", per_step_penalty)
    _check_same_shape("rewards", rewards, "per_step_penalty", per_step_penalty)
    r_rho = _nonneg("rho", rho)
    r = _float(rewards)
    return r - r_rho * per_step_penalty.astype(r.dtype, copy=False)


# --------------------------------------------------------------------------------------------
# One step at a time -- numpy and Python floats. The same equations for code that sees a single
# transition (the env wrapper, through penalty_inputs.step_share). The batched functions validate
# shapes on every call, which on [1, 1] arrays costs more than a grid-maze step itself
# (scripts/bench_penalties.py). These take plain floats and 1-D vectors, and their weights come
# from any `StepWeights` object, checked once: the experiment's `bidirpen_ray.specs.PenaltySpec`
# (checked by the schema). tests/unit/test_penalties.py holds them equal to the batched ones.
# --------------------------------------------------------------------------------------------


class StepWeights(Protocol):
    """The weights :func:`step_penalty` reads (ω_dev, ω_unused, ω_F, ω_R), all >= 0; the
    experiment's :class:`~bidirpen_ray.specs.PenaltySpec` is one."""

    @property
    def omega_dev(self) -> float: ...
    @property
    def omega_unused(self) -> float: ...
    @property
    def omega_f(self) -> float: ...
    @property
    def omega_r(self) -> float: ...


def step_deviation(
    state: np.ndarray,
    reference: np.ndarray,
    *,
    norm: Norm = "squared",
    threshold: float | None = None,
) -> float:
    r"""d_t of one step: :func:`deviation_per_step` for ``B = T = 1`` on 1-D feature vectors.

    Example:
        >>> import numpy as np
        >>> step_deviation(np.array([2.0, 1.0]), np.array([2.0, 2.0]))
        1.0
    """
    # One subtraction into float64 and np.dot: the cheapest numpy form on a 2-6 feature vector.
    diff = np.subtract(state, reference, dtype=np.float64).ravel()
    squared = float(np.dot(diff, diff))
    distance = math.sqrt(squared)
    if threshold is not None and not distance > threshold:
        return 0.0
    return squared if norm == "squared" else distance


def step_unused_off_reference(action: int, optimal_mask: np.ndarray, *, c_unused: float) -> float:
    r"""u_t = C_unused · 1(a_t ∉ A*_t) of one step (§VI.D), discrete actions.

    Example:
        >>> import numpy as np
        >>> step_unused_off_reference(2, np.array([True, False, False]), c_unused=2.0)
        2.0
    """
    return 0.0 if bool(optimal_mask[int(action)]) else float(c_unused)


def step_unused_off_reference_continuous(
    action: np.ndarray, reference_action: np.ndarray, *, c_unused: float, tol: float
) -> float:
    r"""u_t = C_unused · 1(||a_t − a*_t||_∞ > tol) of one step (§VI.D, continuous reading).

    :func:`unused_action_off_reference_continuous` for ``B = T = 1``.

    Example:
        >>> import numpy as np
        >>> step_unused_off_reference_continuous(
        ...     np.array([0.0, 0.5]), np.zeros(2), c_unused=1.0, tol=0.1)
        1.0
    """
    diff = (
        np.asarray(action, dtype=np.float64).ravel()
        - np.asarray(reference_action, dtype=np.float64).ravel()
    )
    if diff.size == 0:
        return 0.0
    return float(c_unused) if float(np.max(np.abs(diff))) > tol else 0.0


def step_adjusted_reward(reward: float, step_penalty: float, *, rho: float) -> float:
    r"""r'_t = r_t − ρ · p_t of one step (§III.B): :func:`adjusted_rewards` for one entry.

    Example:
        >>> step_adjusted_reward(1.0, 2.0, rho=0.1)
        0.8
    """
    return float(reward) - rho * step_penalty


def step_penalty(dev: float, unused: float, *, is_reverse: bool, weights: StepWeights) -> float:
    r"""p_t = ω_D · (ω_dev · d_t + ω_unused · u_t) of one step, D the episode's direction (§III.C).

    :func:`per_step_shares` for ``B = T = 1``.

    Example:
        >>> from types import SimpleNamespace
        >>> w = SimpleNamespace(omega_dev=0.7, omega_unused=0.3, omega_f=1.0, omega_r=0.5)
        >>> round(step_penalty(3.0, 10.0, is_reverse=False, weights=w), 12)
        5.1
    """
    omega_direction = weights.omega_r if is_reverse else weights.omega_f
    return omega_direction * (weights.omega_dev * dev + weights.omega_unused * unused)


# --------------------------------------------------------------------------------------------
# The learner's differentiable terms (§VI.E SAC policy term, §VI.C Diffusion Policy) -- torch
# --------------------------------------------------------------------------------------------


def _check_tensor(name: str, x: object) -> torch.Tensor:
    """``x`` itself if a tensor; a numpy array as a tensor; else ``ValueError``."""
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, np.ndarray):
        return torch.as_tensor(x)
    raise ValueError(f"{name} must be a torch tensor or a numpy array, got {type(x).__name__}")


def _float_tensor(x: torch.Tensor) -> torch.Tensor:
    """``x`` if floating point, else cast to torch's default dtype."""
    return x if x.is_floating_point() else x.to(torch.get_default_dtype())


def _on(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``x`` on ``like``'s device (the same tensor when it is there already)."""
    return x if x.device == like.device else x.to(like.device)


def expected_unused_action_off_reference(
    action_probs: TensorLike, optimal_mask: TensorLike, *, c_unused: float
) -> torch.Tensor:
    r"""Expected off-reference unused-action penalty under π: E_{a∼π(·|s)}[C_unused · 1(a ∉ A*_s)].

    The §VI.D per-step term averaged over the policy's own action distribution instead of the
    action that was taken: ``C_unused · Σ_a π(a|s) · 1(a ∉ A*_s)``. It is the part of P_total
    that a discrete policy can change at state s, so it is what the §VI.E policy objective
    ``J_π = E[α log π − Q + P_total]`` adds for SAC (the deviation term depends on the next
    state only and is constant with respect to π(·|s); docs/method.md, "SAC").

    Args:
        action_probs: π(a|s), ``[..., A]`` (rows sum to 1; not checked, so logits-free callers
            may also pass unnormalised weights). Gradients flow through it.
        optimal_mask: A*_s, ``[..., A]`` bool, True for the optimal actions at s.
        c_unused: C_unused >= 0.

    Returns:
        ``[...]``: the expected penalty per state, in the floating dtype of ``action_probs``
        (torch's default dtype if it is not floating), on its device.

    Raises:
        ValueError: shapes differ, 0-d inputs, a non-boolean ``optimal_mask``, or
            ``c_unused`` < 0.

    Example:
        Three actions, A*_s = {0}; π puts 0.5 on the optimal action:

        >>> import torch
        >>> probs = torch.tensor([[0.5, 0.25, 0.25]])
        >>> a_star = torch.tensor([[True, False, False]])
        >>> expected_unused_action_off_reference(probs, a_star, c_unused=2.0).tolist()
        [1.0]
    """
    action_probs = _check_tensor("action_probs", action_probs)
    optimal_mask = _check_tensor("optimal_mask", optimal_mask)
    _check_same_shape("action_probs", action_probs, "optimal_mask", optimal_mask)
    _check_ndim("action_probs", action_probs, "[..., A] (at least 1 dim)", action_probs.ndim >= 1)
    opt = _on(optimal_mask, action_probs)
    if opt.dtype != torch.bool:
        raise ValueError(f"optimal_mask must be boolean, got dtype {opt.dtype}")
    c = _nonneg("c_unused", c_unused)
    probs = _float_tensor(action_probs)
    off = (~opt).to(probs.dtype)
    return (probs * off).sum(-1) * c


def direction_penalty(
    p_dev: TensorLike, p_unused: TensorLike, *, omega_dev: float, omega_unused: float
) -> torch.Tensor:
    r"""Combined penalty of one direction: P_D = ω_dev · P_D^dev + ω_unused · P_D^unused (§III.B).

    Args:
        p_dev: P_D^dev, any shape (``[B]`` per episode or per state).
        p_unused: P_D^unused, same shape.
        omega_dev: ω_dev >= 0 (paper default 0.7, §V).
        omega_unused: ω_unused >= 0 (paper default 0.3, §V).

    Returns:
        P_D, the shape of ``p_dev``, in its floating dtype, on its device.

    Raises:
        ValueError: shapes differ or a weight is negative.

    Example:
        The paper's combined penalty (§III.D):

        >>> import torch
        >>> p = direction_penalty(
        ...     torch.tensor([3.0]), torch.tensor([10.0]), omega_dev=0.7, omega_unused=0.3)
        >>> round(p.item(), 5)
        5.1
    """
    p_dev = _check_tensor("p_dev", p_dev)
    p_unused = _check_tensor("p_unused", p_unused)
    _check_same_shape("p_dev", p_dev, "p_unused", p_unused)
    w_dev = _nonneg("omega_dev", omega_dev)
    w_unused = _nonneg("omega_unused", omega_unused)
    dev = _float_tensor(p_dev)
    return w_dev * dev + w_unused * _on(p_unused, dev).to(dev.dtype)


def bidirectional_total(
    p_direction: TensorLike, is_reverse: TensorLike, *, omega_f: float, omega_r: float
) -> torch.Tensor:
    r"""Bidirectional weighting, per episode: ω_F · P_F for forward, ω_R · P_R for reverse (§III.C).

    P_total(τ) = ω_F · (P_F + P_unused,F) + ω_R · (P_R + P_unused,R) (§III.C) for a batch in
    which each episode (or transition) has one direction: it contributes only to the term of its
    own direction, so its share of P_total is its own direction's penalty times that direction's
    weight. Summing the result over the batch gives the batch's P_total.
    :func:`per_step_shares` applies the same weights to the sampled per-step shares.

    Args:
        p_direction: P_D of each episode (from :func:`direction_penalty`), ``[B]`` or
            ``[B, T]``.
        is_reverse: ``[B]`` bool, True for reverse-curriculum episodes; broadcast over T.
        omega_f: ω_F >= 0.
        omega_r: ω_R >= 0.

    Returns:
        The weighted penalty, the shape of ``p_direction``, in its floating dtype.

    Raises:
        ValueError: ``p_direction`` is not 1-D/2-D, ``is_reverse`` is not ``[B]`` bool,
            or a weight is negative.

    Example:
        >>> import torch
        >>> p = torch.tensor([5.0, 2.0])
        >>> bidirectional_total(
        ...     p, torch.tensor([False, True]), omega_f=1.0, omega_r=0.5).tolist()
        [5.0, 1.0]
    """
    p = _float_tensor(_check_tensor("p_direction", p_direction))
    is_reverse = _check_tensor("is_reverse", is_reverse)
    _check_ndim("p_direction", p, "[B] or [B, T]", p.ndim in (1, 2))
    _check_is_reverse(
        is_reverse, is_reverse.dtype == torch.bool, _shape(p)[0], "p_direction", _shape(p)
    )
    w_f = _nonneg("omega_f", omega_f)
    w_r = _nonneg("omega_r", omega_r)
    rev = _on(is_reverse, p)
    if p.ndim == 2:
        rev = rev[:, None]
    return torch.where(rev, w_r * p, w_f * p)


def smooth_unused_action_off_reference_continuous(
    actions: TensorLike,
    reference_actions: TensorLike,
    *,
    c_unused: float,
    tol: float,
    temperature: float,
) -> torch.Tensor:
    r"""A differentiable surrogate of :func:`unused_action_off_reference_continuous`:
    ``C_unused · σ((||a_t − a*_t||_∞ − tol) / κ)`` per step, κ = ``temperature`` > 0.

    It tends to the indicator as κ → 0 (0.5 · C_unused exactly on the box's edge). Its gradient
    moves a_t's farthest coordinate towards a*_t; far outside the box it flattens, as the
    indicator does. Diffusion Policy's auxiliary term on the denoised chunk (§VI.C;
    docs/method.md, "Diffusion Policy").

    Args:
        actions: a_t, ``[B, T, D...]`` (trailing dims flattened); gradients flow through it.
        reference_actions: a*_t, same shape.
        c_unused: C_unused >= 0.
        tol: the box half-width, >= 0.
        temperature: κ > 0, in action units.

    Returns:
        ``[B, T]`` in the floating dtype of ``actions``, on its device.

    Raises:
        ValueError: shapes differ, fewer than 3 dims, negative ``c_unused`` or ``tol``, or
            ``temperature`` <= 0.

    Example:
        >>> import torch
        >>> a = torch.tensor([[[0.0, 0.1]]])
        >>> smooth_unused_action_off_reference_continuous(
        ...     a, torch.zeros(1, 1, 2), c_unused=2.0, tol=0.1, temperature=0.05).tolist()
        [[1.0]]
    """
    actions = _check_tensor("actions", actions)
    reference_actions = _check_tensor("reference_actions", reference_actions)
    c, eps = _check_off_reference_continuous(actions, reference_actions, c_unused, tol)
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    B, T = _shape(actions)[:2]
    a = _float_tensor(actions)
    a_ref = _on(reference_actions, a).to(a.dtype)
    dist = torch.amax(abs(a - a_ref).reshape(B, T, -1), dim=-1)
    return torch.sigmoid((dist - eps) / temperature) * c
