"""The paper's penalty equations as pure, batched functions (§III.B–D, §VI.D).

Every function works on numpy arrays *and* torch tensors: the type of the first array
argument decides the backend, the result has that type, and torch results keep autograd and
the input's device. Other array arguments (masks, references) may come in the other backend;
they are converted to the first argument's backend (and device) before use.

Shapes follow one convention: ``B`` episodes (batch), ``T`` time steps, trailing feature dims
``...``. Per-step terms are ``[B, T]``, per-episode terms ``[B]``. A boolean ``mask`` of shape
``[B, T]`` marks the valid steps of padded batches (``True`` = valid); invalid steps contribute
nothing.

How the pieces fit (§III.B–D, §VI.D; README "Method")::

    d_t   = deviation_per_step(s, s*)                       # ||φ(s_t) − φ(s*_t)||²    §III.B
    u_t   = unused_action_off_reference_*(a, A* | a*)       # C_unused · 1(a_t ∉ A*_t)  §VI.D
    C     = unused_action_coverage(a, |A|)                  # C_unused · #unused        §III.D
    E_π u = expected_unused_action_off_reference(π, A*)     # Σ_a π(a|s) u(a), SAC's J_π §VI.E
    P_D   = direction_penalty(P_dev, P_unused)              # ω_dev·P_dev + ω_unused·P_unused
    P     = bidirectional_total(P_D, is_reverse)            # ω_F·P_F or ω_R·P_R        §III.C
    p_t   = per_step_shares(d, u, C, is_reverse, mask)      # Σ_t p_t = P per episode
    r'_t  = adjusted_rewards(r, p, rho=ρ)                   # r_t − ρ·p_t               §III.B

The β·KL(π_θ ‖ π_target) term of the §III.B objective uses :func:`kl_categorical` or
:func:`kl_diag_gaussian`.
"""

from __future__ import annotations

import logging
import math
from typing import Literal, Protocol, TypeVar, get_args

import numpy as np
import torch

__all__ = [
    "Norm",
    "Reduce",
    "StepPenaltyWeights",
    "StepWeights",
    "adjusted_rewards",
    "bidirectional_total",
    "deviation_per_step",
    "direction_penalty",
    "episode_deviation",
    "expected_unused_action_off_reference",
    "kl_categorical",
    "kl_diag_gaussian",
    "per_step_shares",
    "step_adjusted_reward",
    "step_deviation",
    "step_penalty",
    "step_unused_off_reference",
    "step_unused_off_reference_continuous",
    "total_penalty",
    "unused_action_coverage",
    "unused_action_off_reference_continuous",
    "unused_action_off_reference_discrete",
]

logger = logging.getLogger(__name__)

#: The backend type of a call: a function taking an ``ArrayT`` returns the same type.
ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)
#: Any array argument; converted to the backend of the call's first array argument.
AnyArray = np.ndarray | torch.Tensor

#: Deviation norm: ``squared`` = ||·||² (§III.B), ``l2`` = ||·||₂ (§VI.D).
Norm = Literal["squared", "l2"]
#: Episode reduction of per-step deviations: ``sum`` (§III.B) or ``mean`` (§VI.C).
Reduce = Literal["sum", "mean"]


# --------------------------------------------------------------------------------------------
# Private helpers: validation and the few backend-dependent operations.
# --------------------------------------------------------------------------------------------


def _check_array(name: str, x: object) -> None:
    if not isinstance(x, np.ndarray | torch.Tensor):
        raise ValueError(f"{name} must be a numpy array or a torch tensor, got {type(x).__name__}")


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


def _shape(x: AnyArray) -> tuple[int, ...]:
    return tuple(int(n) for n in x.shape)


def _check_same_shape(name_a: str, a: AnyArray, name_b: str, b: AnyArray) -> None:
    if _shape(a) != _shape(b):
        raise ValueError(
            f"{name_a} and {name_b} must have the same shape, "
            f"got {name_a} {_shape(a)} and {name_b} {_shape(b)}"
        )


def _check_ndim(name: str, x: AnyArray, expected: str, ok: bool) -> None:
    if not ok:
        raise ValueError(f"{name} must have shape {expected}, got {_shape(x)}")


def _like(x: AnyArray, like: ArrayT) -> ArrayT:
    """``x`` in the backend (and, for torch, on the device) of ``like``; dtype unchanged."""
    if isinstance(like, torch.Tensor):
        if isinstance(x, torch.Tensor):
            return x if x.device == like.device else x.to(like.device)
        return torch.as_tensor(x, device=like.device)
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return x


def _is_float(x: AnyArray) -> bool:
    if isinstance(x, torch.Tensor):
        return x.is_floating_point()
    return bool(np.issubdtype(x.dtype, np.floating))


def _is_bool(x: AnyArray) -> bool:
    if isinstance(x, torch.Tensor):
        return x.dtype == torch.bool
    return x.dtype == np.bool_


def _is_int(x: AnyArray) -> bool:
    if isinstance(x, torch.Tensor):
        return not (x.is_floating_point() or x.is_complex() or x.dtype == torch.bool)
    return bool(np.issubdtype(x.dtype, np.integer))


def _float(x: ArrayT) -> ArrayT:
    """``x`` if floating point, else cast to float64 (numpy) / the default dtype (torch)."""
    if _is_float(x):
        return x
    if isinstance(x, torch.Tensor):
        return x.to(torch.get_default_dtype())
    return x.astype(np.float64)


def _float_like(x: AnyArray, like: ArrayT) -> ArrayT:
    """``x`` in the backend, device and (floating) dtype of ``like``."""
    y = _like(x, like)
    if isinstance(like, torch.Tensor):
        return y.to(like.dtype)
    return y.astype(like.dtype, copy=False)


def _where(cond: ArrayT, x: ArrayT, y: ArrayT | float) -> ArrayT:
    if isinstance(x, torch.Tensor):
        return torch.where(cond, x, y)
    return np.where(cond, x, y)


def _sqrt(x: ArrayT) -> ArrayT:
    if isinstance(x, torch.Tensor):
        return torch.sqrt(x)
    return np.sqrt(x)


def _safe_sqrt(sq: ArrayT) -> ArrayT:
    """sqrt with gradient 0 (not NaN) at 0: the double-``where`` trick."""
    pos = sq > 0
    return _where(pos, _sqrt(_where(pos, sq, 1.0)), 0.0)


def _arange(n: int, like: ArrayT) -> ArrayT:
    if isinstance(like, torch.Tensor):
        return torch.arange(n, device=like.device)
    return np.arange(n)


def _zeros(shape: tuple[int, ...], like: ArrayT, kind: Literal["like", "bool"] = "like") -> ArrayT:
    """Zeros in ``like``'s backend/device, with ``like``'s dtype or boolean."""
    if isinstance(like, torch.Tensor):
        dtype = torch.bool if kind == "bool" else like.dtype
        return torch.zeros(shape, dtype=dtype, device=like.device)
    return np.zeros(shape, dtype=np.bool_ if kind == "bool" else like.dtype)


def _argwhere(x: ArrayT) -> list[list[int]]:
    """Indices of the True entries, one list per entry (both backends)."""
    if isinstance(x, torch.Tensor):
        return [[int(i) for i in row] for row in torch.nonzero(x).tolist()]
    return [[int(i) for i in row] for row in np.argwhere(x).tolist()]


def _batch_rows(B: int, T: int, like: ArrayT) -> ArrayT:
    """``[B, T]`` index array whose row b is all b."""
    if isinstance(like, torch.Tensor):
        return torch.arange(B, device=like.device)[:, None].expand(B, T)
    return np.broadcast_to(np.arange(B)[:, None], (B, T))


def _index(actions: ArrayT) -> ArrayT:
    """Action ids as an index array (int64 for torch, intp for numpy)."""
    if isinstance(actions, torch.Tensor):
        return actions.long()
    return actions.astype(np.intp, copy=False)


def _amax_last(x: ArrayT) -> ArrayT:
    if isinstance(x, torch.Tensor):
        return torch.amax(x, dim=-1)
    return np.amax(x, axis=-1)


def _sigmoid(x: ArrayT) -> ArrayT:
    if isinstance(x, torch.Tensor):
        return torch.sigmoid(x)
    return 1.0 / (1.0 + np.exp(-x))


def _take_last(x: ArrayT, idx: ArrayT) -> ArrayT:
    """``x[b, t, idx[b, t]]`` for ``x`` ``[B, T, A]`` and ``idx`` ``[B, T]``."""
    if isinstance(x, torch.Tensor):
        return torch.gather(x, -1, idx[..., None])[..., 0]
    return np.take_along_axis(x, idx[..., None], axis=-1)[..., 0]


def _mask(mask: AnyArray | None, like: ArrayT, bt: tuple[int, int]) -> ArrayT | None:
    """The validated ``[B, T]`` boolean mask in ``like``'s backend, or ``None``."""
    if mask is None:
        return None
    _check_array("mask", mask)
    if _shape(mask) != bt:
        raise ValueError(f"mask must have shape [B, T] = {bt}, got {_shape(mask)}")
    if not _is_bool(mask):
        raise ValueError(f"mask must be boolean (True = valid step), got dtype {mask.dtype}")
    return _like(mask, like)


def _check_action_range(actions: ArrayT, num_actions: int, valid: ArrayT | None) -> None:
    """``ValueError`` naming the first valid step whose action id is outside [0, num_actions)."""
    bad = (actions < 0) | (actions >= num_actions)
    if valid is not None:
        bad = bad & valid
    if bool(bad.any()):
        b, t = _argwhere(bad)[0]
        raise ValueError(
            f"action ids must lie in [0, {num_actions - 1}] (num_actions={num_actions}), "
            f"got {int(actions[b, t])} at episode {b}, step {t}"
        )


def _check_discrete_actions(actions: AnyArray) -> None:
    _check_ndim("actions", actions, "[B, T] (integer action ids)", actions.ndim == 2)
    if _is_float(actions):
        raise ValueError(
            "actions are floating point; unused-action coverage is only defined for discrete "
            "action sets (integer action ids). For continuous actions use "
            "unused_action_off_reference_continuous (unused-action mode 'off_reference')."
        )
    if not _is_int(actions):
        raise ValueError(f"actions must be integer action ids, got dtype {actions.dtype}")


# --------------------------------------------------------------------------------------------
# Deviation penalty (§III.B, §III.C, §VI.D)
# --------------------------------------------------------------------------------------------


def deviation_per_step(
    states: ArrayT,
    reference: AnyArray,
    *,
    norm: Norm = "squared",
    threshold: float | None = None,
    mask: AnyArray | None = None,
) -> ArrayT:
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
        d, ``[B, T]``, floating point: the dtype of ``states`` if floating, else float64 (numpy)
        or torch's default dtype. Differentiable w.r.t. ``states`` (the L2 norm has gradient 0,
        not NaN, where s_t = s*_t).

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
    valid = _mask(mask, states, (B, T))

    s = _float(states)
    s_ref = _float_like(reference, s)
    n_features = math.prod(_shape(states)[2:])
    diff = (s - s_ref).reshape(B, T, n_features)
    sq = (diff * diff).sum(-1)
    l2 = _safe_sqrt(sq)
    d = sq if norm == "squared" else l2
    if h is not None:
        d = _where(l2 > h, d, 0.0)
    if valid is not None:
        d = _where(valid, d, 0.0)
    return d


def episode_deviation(
    per_step: ArrayT, *, reduce: Reduce = "sum", mask: AnyArray | None = None
) -> ArrayT:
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
    valid = _mask(mask, per_step, (B, T))
    x = _float(per_step)
    if valid is not None:
        x = _where(valid, x, 0.0)
    total = x.sum(-1)
    if reduce == "sum":
        return total
    if valid is None:
        return total / max(T, 1)
    count = _float_like(valid.sum(-1), total)
    return total / _where(count > 0, count, 1.0)


# --------------------------------------------------------------------------------------------
# Unused-action penalty (§III.B, §III.D, §VI.D)
# --------------------------------------------------------------------------------------------


def unused_action_coverage(
    actions: ArrayT,
    num_actions: int,
    *,
    c_unused: float,
    mask: AnyArray | None = None,
) -> ArrayT:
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
        P_unused, ``[B]``: float64 (numpy) or torch's default dtype on ``actions``' device.
        An episode with no valid step has all ``num_actions`` actions unused.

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
    valid = _mask(mask, actions, (B, T))
    _check_action_range(actions, int(num_actions), valid)

    rows = _batch_rows(B, T, actions)
    a = _index(actions)
    used = _zeros((B, int(num_actions)), actions, "bool")
    # Scatter "taken" flags; only valid steps, so padding ids never count as taken.
    if valid is None:
        used[rows, a] = True
    else:
        used[rows[valid], a[valid]] = True
    n_unused = num_actions - used.sum(-1)
    return _float(n_unused) * c


def unused_action_off_reference_discrete(
    actions: ArrayT,
    optimal_mask: AnyArray,
    *,
    c_unused: float,
    mask: AnyArray | None = None,
) -> ArrayT:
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
        u, ``[B, T]``: float64 (numpy) or torch's default dtype on ``actions``' device.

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
    opt = _like(optimal_mask, actions)
    _check_ndim("optimal_mask", opt, "[B, T, A]", opt.ndim == 3)
    if _shape(opt)[:2] != _shape(actions):
        raise ValueError(
            "optimal_mask must have shape [B, T, A] with [B, T] = actions.shape, "
            f"got optimal_mask {_shape(opt)} and actions {_shape(actions)}"
        )
    if not _is_bool(opt):
        raise ValueError(f"optimal_mask must be boolean, got dtype {opt.dtype}")
    c = _nonneg("c_unused", c_unused)
    B, T = _shape(actions)
    n_act = _shape(opt)[2]
    valid = _mask(mask, actions, (B, T))
    _check_action_range(actions, n_act, valid)
    if n_act == 0:  # then no step is valid (else the range check above would have failed)
        return _float(_zeros((B, T), actions, "bool"))

    a = _index(actions)
    if valid is not None:
        a = _where(valid, a, 0)  # padding may hold any id; it is masked out below
    off = ~_take_last(opt, a)
    if valid is not None:
        off = off & valid
    return _float(off) * c


def _check_off_reference_continuous(
    actions: AnyArray, reference_actions: AnyArray, c_unused: float, tol: float
) -> tuple[float, float]:
    """The shared argument checks of the continuous off-reference terms; returns (C, tol)."""
    _check_array("actions", actions)
    _check_array("reference_actions", reference_actions)
    _check_same_shape("actions", actions, "reference_actions", reference_actions)
    _check_ndim("actions", actions, "[B, T, D...] (at least 3 dims)", actions.ndim >= 3)
    return _nonneg("c_unused", c_unused), _nonneg("tol", tol)


def unused_action_off_reference_continuous(
    actions: ArrayT,
    reference_actions: AnyArray,
    *,
    c_unused: float,
    tol: float,
    mask: AnyArray | None = None,
) -> ArrayT:
    r"""Per-step unused-action penalty for continuous actions: C_unused · 1(||a_t − a*_t||_∞ > tol).

    The continuous reading of "a_t ∉ A*" (§VI.D): A*_t is the tol-box around the reference
    action a*_t.

    Args:
        actions: a_t, ``[B, T, D...]`` (trailing dims flattened).
        reference_actions: a*_t, same shape.
        c_unused: C_unused >= 0 (C_p in §VI.D).
        tol: the box half-width, >= 0.
        mask: ``[B, T]`` bool, True on valid steps; invalid steps give 0.

    Returns:
        u, ``[B, T]``, in the floating dtype of ``actions`` (float64 / torch default if integer).
        Not differentiable (an indicator).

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
    c, eps = _check_off_reference_continuous(actions, reference_actions, c_unused, tol)
    B, T = _shape(actions)[:2]
    valid = _mask(mask, actions, (B, T))

    a = _float(actions)
    a_ref = _float_like(reference_actions, a)
    n_dims = math.prod(_shape(actions)[2:])
    if n_dims == 0:
        return _zeros((B, T), a)
    dist = _amax_last(abs(a - a_ref).reshape(B, T, n_dims))
    off = dist > eps
    if valid is not None:
        off = off & valid
    return _float_like(off, a) * c


def smooth_unused_action_off_reference_continuous(
    actions: ArrayT,
    reference_actions: AnyArray,
    *,
    c_unused: float,
    tol: float,
    temperature: float,
) -> ArrayT:
    r"""A differentiable surrogate of :func:`unused_action_off_reference_continuous`:
    ``C_unused · σ((||a_t − a*_t||_∞ − tol) / κ)`` per step, κ = ``temperature`` > 0.

    It tends to the indicator as κ → 0 (0.5 · C_unused exactly on the box's edge). Its gradient
    moves a_t's farthest coordinate towards a*_t; far outside the box it flattens, as the
    indicator does. Diffusion Policy's auxiliary term on the denoised chunk (§VI.C, DESIGN.md).

    Args:
        actions: a_t, ``[B, T, D...]`` (trailing dims flattened); gradients flow through it.
        reference_actions: a*_t, same shape.
        c_unused: C_unused >= 0.
        tol: the box half-width, >= 0.
        temperature: κ > 0, in action units.

    Returns:
        ``[B, T]`` in the floating dtype of ``actions``.

    Example:
        >>> import numpy as np
        >>> a = np.array([[[0.0, 0.1]]])
        >>> smooth_unused_action_off_reference_continuous(
        ...     a, np.zeros((1, 1, 2)), c_unused=2.0, tol=0.1, temperature=0.05).tolist()
        [[1.0]]
    """
    c, eps = _check_off_reference_continuous(actions, reference_actions, c_unused, tol)
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    B, T = _shape(actions)[:2]
    a = _float(actions)
    a_ref = _float_like(reference_actions, a)
    dist = _amax_last(abs(a - a_ref).reshape(B, T, -1))
    return _sigmoid((dist - eps) / temperature) * c


def expected_unused_action_off_reference(
    action_probs: ArrayT, optimal_mask: AnyArray, *, c_unused: float
) -> ArrayT:
    r"""Expected off-reference unused-action penalty under π: E_{a∼π(·|s)}[C_unused · 1(a ∉ A*_s)].

    The §VI.D per-step term averaged over the policy's own action distribution instead of the
    action that was taken: ``C_unused · Σ_a π(a|s) · 1(a ∉ A*_s)``. It is the part of P_total
    that a discrete policy can change at state s, so it is what the §VI.E policy objective
    ``J_π = E[α log π − Q + P_total]`` adds for SAC (the deviation term depends on the next
    state only and is constant with respect to π(·|s)). Differentiable w.r.t. ``action_probs``.

    Args:
        action_probs: π(a|s), ``[..., A]`` (rows sum to 1; not checked, so logits-free callers
            may also pass unnormalised weights).
        optimal_mask: A*_s, ``[..., A]`` bool, True for the optimal actions at s.
        c_unused: C_unused >= 0.

    Returns:
        ``[...]``: the expected penalty per state, in the floating dtype of ``action_probs``.

    Raises:
        ValueError: shapes differ, 0-d inputs, a non-boolean ``optimal_mask``, or
            ``c_unused`` < 0.

    Example:
        Three actions, A*_s = {0}; π puts 0.5 on the optimal action:

        >>> import numpy as np
        >>> probs = np.array([[0.5, 0.25, 0.25]])
        >>> a_star = np.array([[True, False, False]])
        >>> expected_unused_action_off_reference(probs, a_star, c_unused=2.0).tolist()
        [1.0]
    """
    _check_array("action_probs", action_probs)
    _check_array("optimal_mask", optimal_mask)
    _check_same_shape("action_probs", action_probs, "optimal_mask", optimal_mask)
    _check_ndim("action_probs", action_probs, "[..., A] (at least 1 dim)", action_probs.ndim >= 1)
    opt = _like(optimal_mask, action_probs)
    if not _is_bool(opt):
        raise ValueError(f"optimal_mask must be boolean, got dtype {opt.dtype}")
    c = _nonneg("c_unused", c_unused)
    probs = _float(action_probs)
    off = _float_like(~opt, probs)
    return (probs * off).sum(-1) * c


# --------------------------------------------------------------------------------------------
# Combination (§III.B, §III.C) and reward shaping (§III.B objective)
# --------------------------------------------------------------------------------------------


def direction_penalty(
    p_dev: ArrayT, p_unused: AnyArray, *, omega_dev: float, omega_unused: float
) -> ArrayT:
    r"""Combined penalty of one direction: P_D = ω_dev · P_D^dev + ω_unused · P_D^unused (§III.B).

    Args:
        p_dev: P_D^dev, any shape (``[B]`` per episode or ``[B, T]`` per step).
        p_unused: P_D^unused, same shape.
        omega_dev: ω_dev >= 0 (paper default 0.7, §V).
        omega_unused: ω_unused >= 0 (paper default 0.3, §V).

    Returns:
        P_D, the shape of ``p_dev``, in its floating dtype.

    Raises:
        ValueError: shapes differ or a weight is negative.

    Example:
        The paper's combined penalty (§III.D):

        >>> import numpy as np
        >>> direction_penalty(np.array([3.0]), np.array([10.0]), omega_dev=0.7, omega_unused=0.3)
        array([5.1])
    """
    _check_array("p_dev", p_dev)
    _check_array("p_unused", p_unused)
    _check_same_shape("p_dev", p_dev, "p_unused", p_unused)
    w_dev = _nonneg("omega_dev", omega_dev)
    w_unused = _nonneg("omega_unused", omega_unused)
    dev = _float(p_dev)
    return w_dev * dev + w_unused * _float_like(p_unused, dev)


def _direction_weights(
    p: ArrayT, is_reverse: AnyArray, omega_f: float, omega_r: float, name: str
) -> ArrayT:
    """ω_F · p on forward episodes, ω_R · p on reverse ones (``is_reverse`` broadcast over T)."""
    _check_array("is_reverse", is_reverse)
    _check_ndim(name, p, "[B] or [B, T]", p.ndim in (1, 2))
    B = _shape(p)[0]
    if _shape(is_reverse) != (B,):
        raise ValueError(
            f"is_reverse must have shape [B] = ({B},) to match {name} {_shape(p)}, "
            f"got {_shape(is_reverse)}"
        )
    if not _is_bool(is_reverse):
        raise ValueError(f"is_reverse must be boolean, got dtype {is_reverse.dtype}")
    w_f = _nonneg("omega_f", omega_f)
    w_r = _nonneg("omega_r", omega_r)
    rev = _like(is_reverse, p)
    if p.ndim == 2:
        rev = rev[:, None]
    return _where(rev, w_r * p, w_f * p)


def bidirectional_total(
    p_direction: ArrayT, is_reverse: AnyArray, *, omega_f: float, omega_r: float
) -> ArrayT:
    r"""Bidirectional weighting, per episode: ω_F · P_F for forward, ω_R · P_R for reverse (§III.C).

    P_total(τ) = ω_F · (P_F + P_unused,F) + ω_R · (P_R + P_unused,R) (§III.C) for a batch in
    which each episode has one direction: an episode contributes only to the term of its own
    direction, so its share of P_total is its own direction's penalty times that direction's
    weight. Summing the result over the batch gives the batch's P_total.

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
        >>> import numpy as np
        >>> p = np.array([5.1, 2.0])
        >>> bidirectional_total(p, np.array([False, True]), omega_f=1.0, omega_r=0.5).tolist()
        [5.1, 1.0]
    """
    _check_array("p_direction", p_direction)
    return _direction_weights(_float(p_direction), is_reverse, omega_f, omega_r, "p_direction")


def total_penalty(
    p_forward: ArrayT, p_reverse: AnyArray, *, omega_f: float, omega_r: float
) -> ArrayT:
    r"""The paper's P_total = ω_F · P_F + ω_R · P_R, literally (§III.C, §VI.D).

    Use this when both directions' penalties are known for the same item (e.g. summed over
    the forward and over the reverse episodes of a batch); for a batch of single-direction
    episodes use :func:`bidirectional_total`.

    Args:
        p_forward: P_F = ω_dev · P_F^dev + ω_unused · P_F^unused, any shape.
        p_reverse: P_R, same shape.
        omega_f: ω_F >= 0.
        omega_r: ω_R >= 0.

    Returns:
        P_total, the shape of ``p_forward``, in its floating dtype.

    Raises:
        ValueError: shapes differ or a weight is negative.

    Example:
        >>> import numpy as np
        >>> total_penalty(np.array(5.1), np.array(2.0), omega_f=0.5, omega_r=0.5).item()
        3.55
    """
    _check_array("p_forward", p_forward)
    _check_array("p_reverse", p_reverse)
    _check_same_shape("p_forward", p_forward, "p_reverse", p_reverse)
    w_f = _nonneg("omega_f", omega_f)
    w_r = _nonneg("omega_r", omega_r)
    fwd = _float(p_forward)
    return w_f * fwd + w_r * _float_like(p_reverse, fwd)


def _valid_steps(lengths_or_mask: AnyArray, like: ArrayT, bt: tuple[int, int]) -> ArrayT:
    """``[B, T]`` bool valid-step mask from episode lengths ``[B]`` or a ``[B, T]`` mask."""
    _check_array("lengths_or_mask", lengths_or_mask)
    x = _like(lengths_or_mask, like)
    B, T = bt
    if _is_bool(x):
        if _shape(x) != bt:
            raise ValueError(f"lengths_or_mask as a mask must have shape {bt}, got {_shape(x)}")
        return x
    if not _is_int(x):
        raise ValueError(
            "lengths_or_mask must be integer episode lengths [B] or a boolean mask [B, T], "
            f"got dtype {x.dtype}"
        )
    if _shape(x) != (B,):
        raise ValueError(f"lengths_or_mask as lengths must have shape ({B},), got {_shape(x)}")
    if bool(((x < 0) | (x > T)).any()):
        raise ValueError(f"episode lengths must lie in [0, T={T}], got {x.tolist()}")
    return _arange(T, x)[None, :] < x[:, None]


def per_step_shares(
    dev_per_step: ArrayT,
    unused_per_step: AnyArray | None,
    coverage_per_episode: AnyArray | None,
    is_reverse: AnyArray,
    lengths_or_mask: AnyArray,
    *,
    omega_dev: float,
    omega_unused: float,
    omega_f: float,
    omega_r: float,
    dev_reduce: Reduce = "sum",
) -> ArrayT:
    r"""Per-step penalty shares p_t with Σ_t p_t = the episode's P_total (§III.B–C; README Method).

    The §III.B objective subtracts ρ · P(τ_c) inside Σ_t; to shape rewards step by step the
    episode penalty is split into per-step shares. For an episode of direction D ∈ {F, R}::

        p_t = ω_D · (ω_dev · d_t + ω_unused · (u_t + 1(t = t_last) · C))

    where d_t is the per-step deviation (divided by the number of valid steps n when
    ``dev_reduce="mean"``), u_t the per-step off-reference unused-action penalty, C the
    episode-level coverage penalty and t_last the episode's last valid step. Hence
    Σ_t p_t = ω_D · (ω_dev · P_D^dev + ω_unused · P_D^unused). Invalid steps get 0.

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
    valid = _valid_steps(lengths_or_mask, dev, (B, T))

    dev = _where(valid, dev, 0.0)
    if dev_reduce == "mean":
        count = _float_like(valid.sum(-1), dev)
        dev = dev / _where(count > 0, count, 1.0)[:, None]
    unused = _zeros((B, T), dev)
    if unused_per_step is not None:
        _check_array("unused_per_step", unused_per_step)
        _check_same_shape("unused_per_step", unused_per_step, "dev_per_step", dev_per_step)
        unused = _where(valid, _float_like(unused_per_step, dev), 0.0)
    if coverage_per_episode is not None:
        _check_array("coverage_per_episode", coverage_per_episode)
        if _shape(coverage_per_episode) != (B,):
            raise ValueError(
                f"coverage_per_episode must have shape [B] = ({B},), "
                f"got {_shape(coverage_per_episode)}"
            )
        cov = _float_like(coverage_per_episode, dev)
        has_valid = valid.any(-1)
        lost = (~has_valid) & (cov != 0)
        if bool(lost.any()):
            raise ValueError(
                "coverage_per_episode is non-zero for episode(s) without valid steps "
                f"{[i[0] for i in _argwhere(lost)]}: there is no last step to put it on"
            )
        if T > 0:
            t_idx = _arange(T, dev)[None, :]
            last = _amax_last(_where(valid, t_idx, -1))  # -1: no valid step
            on_last = (t_idx == last[:, None]) & valid
            unused = unused + _where(on_last, cov[:, None], 0.0)

    per_step = w_dev * dev + w_unused * unused
    return _direction_weights(per_step, is_reverse, omega_f, omega_r, "dev_per_step")


def adjusted_rewards(rewards: ArrayT, per_step_penalty: AnyArray, *, rho: float) -> ArrayT:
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
    return r - r_rho * _float_like(per_step_penalty, r)


# --------------------------------------------------------------------------------------------
# One step at a time: the same equations for code that sees a single transition (an env wrapper
# or an EnvRunner piece). The batched functions validate shapes and dispatch backends on every
# call, which costs ~0.4 ms per step on [1, 1] arrays -- more than a grid-maze step itself
# (scripts/bench_penalties.py). These take plain floats and 1-D vectors, and their weights come
# from any `StepWeights` object, checked once: `StepPenaltyWeights` here, or the experiment's
# `bidirpen_ray.specs.PenaltySpec` (checked by the schema). tests/unit/test_penalties.py holds
# them equal to the batched functions.
# --------------------------------------------------------------------------------------------


class StepWeights(Protocol):
    """The weights :func:`step_penalty` reads (ω_dev, ω_unused, ω_F, ω_R, C_unused), all >= 0."""

    @property
    def omega_dev(self) -> float: ...
    @property
    def omega_unused(self) -> float: ...
    @property
    def omega_f(self) -> float: ...
    @property
    def omega_r(self) -> float: ...
    @property
    def c_unused(self) -> float: ...


class StepPenaltyWeights:
    """Validated weights for :func:`step_penalty` (ω_dev, ω_unused, ω_F, ω_R, C_unused).

    Raises:
        ValueError: any weight negative or not finite.
    """

    __slots__ = ("c_unused", "omega_dev", "omega_f", "omega_r", "omega_unused")

    def __init__(
        self,
        *,
        omega_dev: float,
        omega_unused: float,
        omega_f: float,
        omega_r: float,
        c_unused: float = 1.0,
    ) -> None:
        self.omega_dev = _nonneg("omega_dev", omega_dev)
        self.omega_unused = _nonneg("omega_unused", omega_unused)
        self.omega_f = _nonneg("omega_f", omega_f)
        self.omega_r = _nonneg("omega_r", omega_r)
        self.c_unused = _nonneg("c_unused", c_unused)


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
    r"""u_t = C_unused · 1(a_t ∉ A*_t) of one step (§VI.D), discrete actions."""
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

    Example:
        >>> w = StepPenaltyWeights(omega_dev=0.7, omega_unused=0.3, omega_f=1.0, omega_r=0.5)
        >>> round(step_penalty(3.0, 10.0, is_reverse=False, weights=w), 12)
        5.1
    """
    omega_direction = weights.omega_r if is_reverse else weights.omega_f
    return omega_direction * (weights.omega_dev * dev + weights.omega_unused * unused)


# --------------------------------------------------------------------------------------------
# KL term β · KL(π_θ ‖ π_target) (§III.B objective, §VI.A "PPO + KL")
# --------------------------------------------------------------------------------------------


def _log_softmax(x: ArrayT) -> ArrayT:
    if isinstance(x, torch.Tensor):
        # As stable as torch.log_softmax, whose CPU kernel goes multi-threaded even for tiny
        # inputs and was measured at ~6 ms per call on a 2-core machine (vs. 0.05 ms here).
        return x - torch.logsumexp(x, dim=-1, keepdim=True)
    m = np.max(x, axis=-1, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    z = x - m
    with np.errstate(divide="ignore"):
        return z - np.log(np.sum(np.exp(z), axis=-1, keepdims=True))


def _exp(x: ArrayT) -> ArrayT:
    if isinstance(x, torch.Tensor):
        return torch.exp(x)
    return np.exp(x)


def kl_categorical(logits_p: ArrayT, logits_q: AnyArray) -> ArrayT:
    r"""KL(π ‖ π_target) = Σ_a π(a) (log π(a) − log π_target(a)) for categorical policies.

    The β · KL(π_θ(·|c_t) ‖ π_target(·|c_t)) term of the §III.B objective, computed from
    logits with log_softmax (no overflow for large logits). Actions with π(a) = 0
    (logit −inf, e.g. action masking) contribute 0; π(a) > 0 = π_target(a) gives +inf.

    Args:
        logits_p: logits of π_θ, ``[..., A]``.
        logits_q: logits of π_target, same shape.

    Returns:
        KL per row, ``[...]`` (the last dim summed), in the floating dtype of ``logits_p``;
        differentiable w.r.t. both arguments for torch.

    Raises:
        ValueError: shapes differ or the inputs are 0-d.

    Example:
        >>> import numpy as np
        >>> p, q = np.log(np.array([0.5, 0.5])), np.log(np.array([0.9, 0.1]))
        >>> round(kl_categorical(p, q).item(), 6)  # 0.5·ln(0.5/0.9) + 0.5·ln(0.5/0.1)
        0.510826
    """
    _check_array("logits_p", logits_p)
    _check_array("logits_q", logits_q)
    _check_same_shape("logits_p", logits_p, "logits_q", logits_q)
    _check_ndim("logits_p", logits_p, "[..., A] (at least 1 dim)", logits_p.ndim >= 1)
    lp = _float(logits_p)
    log_p = _log_softmax(lp)
    log_q = _log_softmax(_float_like(logits_q, lp))
    p = _exp(log_p)
    # Double where: 0 · (−inf) would be NaN in the value and in the gradient.
    with np.errstate(invalid="ignore"):
        diff = _where(p > 0, log_p - log_q, 0.0)
    return (p * diff).sum(-1)


def kl_diag_gaussian(
    mean_p: ArrayT, log_std_p: AnyArray, mean_q: AnyArray, log_std_q: AnyArray
) -> ArrayT:
    r"""KL(N(μ_p, σ_p²) ‖ N(μ_q, σ_q²)) for diagonal Gaussians, summed over action dims.

    The β · KL(π_θ ‖ π_target) term (§III.B) for continuous policies; per dimension
    log σ_q − log σ_p + (σ_p² + (μ_p − μ_q)²) / (2 σ_q²) − 1/2, computed from log σ so the
    variance ratio never over/underflows through σ itself.

    Args:
        mean_p: μ_p of π_θ, ``[..., D]``.
        log_std_p: log σ_p, same shape.
        mean_q: μ_q of π_target, same shape.
        log_std_q: log σ_q, same shape.

    Returns:
        KL per row, ``[...]``, in the floating dtype of ``mean_p``.

    Raises:
        ValueError: shapes differ or the inputs are 0-d.

    Example:
        >>> import numpy as np
        >>> z = np.zeros((1, 2))
        >>> kl_diag_gaussian(z, z, np.ones((1, 2)), z).tolist()  # 2 dims × (1² / 2)
        [1.0]
    """
    names = ("mean_p", "log_std_p", "mean_q", "log_std_q")
    args = (mean_p, log_std_p, mean_q, log_std_q)
    for name, arg in zip(names, args, strict=True):
        _check_array(name, arg)
    for name, arg in zip(names[1:], args[1:], strict=True):
        _check_same_shape("mean_p", mean_p, name, arg)
    _check_ndim("mean_p", mean_p, "[..., D] (at least 1 dim)", mean_p.ndim >= 1)
    mu_p = _float(mean_p)
    ls_p, mu_q, ls_q = (_float_like(x, mu_p) for x in args[1:])
    log_ratio = ls_p - ls_q
    z = (mu_p - mu_q) * _exp(-ls_q)
    per_dim = -log_ratio + 0.5 * (_exp(2.0 * log_ratio) + z * z) - 0.5
    return per_dim.sum(-1)
