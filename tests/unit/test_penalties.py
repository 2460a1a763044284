"""Unit tests for bidirpen_ray.penalties: the paper's example, loop references, errors.

The property tests compare each vectorised function with a plain-Python loop over episodes
and steps (TorchRL style), on random shapes, values, masks and both backends. Values are
multiples of 1/4 in a small range, so squared distances are exact in float64 and the
threshold comparison cannot differ between the loop and the vectorised code by rounding.
"""

from __future__ import annotations

import doctest
import math
import re
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from bidirpen_ray import penalties
from bidirpen_ray.penalties import (
    adjusted_rewards,
    bidirectional_total,
    deviation_per_step,
    direction_penalty,
    episode_deviation,
    kl_categorical,
    kl_diag_gaussian,
    per_step_shares,
    total_penalty,
    unused_action_coverage,
    unused_action_off_reference_continuous,
    unused_action_off_reference_discrete,
)

BACKENDS = ("numpy", "torch")
PROPERTY = settings(max_examples=100, deadline=None)


def to_backend(backend: str, x: Any) -> Any:
    """``x`` as a numpy array or a torch tensor, keeping its dtype (float64/int64/bool)."""
    arr = np.asarray(x)
    return arr if backend == "numpy" else torch.as_tensor(arr)


def to_numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def assert_backend(out: Any, backend: str) -> None:
    expected = np.ndarray if backend == "numpy" else torch.Tensor
    assert isinstance(out, expected), f"{backend} input gave {type(out).__name__}"


# --------------------------------------------------------------------------------------------
# Strategies
# --------------------------------------------------------------------------------------------

quarters = st.integers(-12, 12).map(lambda v: v / 4)
deltas = st.sampled_from([0.0, 0.0, 0.0, 0.25, 0.5, -0.5, 1.0, -1.0, 3.0, 0.75])
weights = st.sampled_from([0.0, 0.3, 0.5, 0.7, 1.0, 2.5])


@st.composite
def batch_dims(draw: st.DrawFn, max_b: int = 4, max_t: int = 6) -> tuple[int, int]:
    return draw(st.integers(0, max_b)), draw(st.integers(0, max_t))


def float_array(shape: tuple[int, ...]) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, shape, elements=quarters)


def bool_array(shape: tuple[int, ...]) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.bool_, shape)


@st.composite
def optional_mask(draw: st.DrawFn, bt: tuple[int, int]) -> np.ndarray | None:
    return draw(st.none() | bool_array(bt))


def int_array(shape: tuple[int, ...], low: int, high: int) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.int64, shape, elements=st.integers(low, high))


def is_valid(mask: np.ndarray | None, b: int, t: int) -> bool:
    return True if mask is None else bool(mask[b, t])


# --------------------------------------------------------------------------------------------
# Plain-loop references
# --------------------------------------------------------------------------------------------


def loop_deviation(
    states: np.ndarray, ref: np.ndarray, norm: str, threshold: float | None, mask: Any
) -> list[list[float]]:
    B, T = states.shape[:2]
    out = []
    for b in range(B):
        row = []
        for t in range(T):
            xs, ys = states[b, t].ravel().tolist(), ref[b, t].ravel().tolist()
            sq = sum((x - y) ** 2 for x, y in zip(xs, ys, strict=True))
            dist = math.sqrt(sq)
            d = sq if norm == "squared" else dist
            if threshold is not None and not dist > threshold:
                d = 0.0
            row.append(d if is_valid(mask, b, t) else 0.0)
        out.append(row)
    return out


def loop_episode(per_step: np.ndarray, reduce: str, mask: Any) -> list[float]:
    out = []
    for b in range(per_step.shape[0]):
        vals = [float(v) for t, v in enumerate(per_step[b]) if is_valid(mask, b, t)]
        total = sum(vals)
        out.append(total if reduce == "sum" else (total / len(vals) if vals else 0.0))
    return out


def loop_coverage(actions: np.ndarray, num_actions: int, c: float, mask: Any) -> list[float]:
    out = []
    for b in range(actions.shape[0]):
        taken = {int(a) for t, a in enumerate(actions[b]) if is_valid(mask, b, t)}
        out.append(c * (num_actions - len(taken)))
    return out


# --------------------------------------------------------------------------------------------
# The paper's numerical example (§III.D)
# --------------------------------------------------------------------------------------------

# Cells are (row, col) with the row growing downwards (matrix indexing), so "down" = row + 1
# and "right" = col + 1; the diagonal move is down-right.
MOVES = {"up": (-1, 0), "down": (1, 0), "left": (0, -1), "right": (0, 1), "diagonal": (1, 1)}
OPTIMAL = [(1, 1), (2, 2), (3, 3), (4, 4), (5, 5)]
ACTUAL = [(1, 1), (2, 1), (3, 2), (4, 3), (5, 5)]

# Reading A, the paper's own list of actions (up, down, left, right, diagonal): the actual
# path is down, diagonal, diagonal, then (4,3) → (5,5), which is no single move: diagonal to
# (5,4) then right (the paper lists cells, not every intermediate one).
READING_5 = (
    ("up", "down", "left", "right", "diagonal"),
    ["down", "diagonal", "diagonal", "diagonal", "right"],
)
# Reading B, four cardinal actions, each diagonal step made of a down and a right move.
READING_4 = (
    ("up", "down", "left", "right"),
    ["down", "down", "right", "down", "right", "down", "right", "right"],
)


def _visits(moves: list[str]) -> list[tuple[int, int]]:
    cell, cells = (1, 1), [(1, 1)]
    for m in moves:
        cell = (cell[0] + MOVES[m][0], cell[1] + MOVES[m][1])
        cells.append(cell)
    return cells


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("reading", [READING_5, READING_4], ids=["5-actions", "4-actions"])
def test_paper_numerical_example(backend: str, reading: tuple[tuple[str, ...], list[str]]) -> None:
    """§III.D exactly: P_dev = 3, P_unused = 5 · 2 = 10, P_total = 0.7·3 + 0.3·10 = 5.1.

    Which action set makes "the agent did not use up and left" (2 unused actions) true?
    Coordinates must be (row, col) with the row growing downwards: with (x, y) and y up, the
    path's first move (1,1) → (2,1) would be "right" and its last leg would go up, so "up"
    would be used, contradicting the paper. With (row, col), the path only goes down, right
    and down-right. Then both the paper's literal 5-action list {up, down, left, right,
    diagonal} and the 4 cardinal moves (diagonal = down + right) leave exactly {up, left}
    unused. An 8-action set (4 cardinal + 4 diagonal moves) cannot match: the path uses at
    most 3 distinct moves, leaving >= 5 unused. Both consistent readings are tested; the
    coverage mode counts num_actions − #distinct actions taken.
    """
    action_names, moves = reading
    # The move sequence really walks the paper's actual path (through every listed cell).
    visited = _visits(moves)
    assert [c for c in visited if c in ACTUAL] == ACTUAL
    assert visited[-1] == (5, 5)

    states = to_backend(backend, np.array([ACTUAL], dtype=np.float64))
    optimal = to_backend(backend, np.array([OPTIMAL], dtype=np.float64))
    d = deviation_per_step(states, optimal, norm="squared")
    assert to_numpy(d).tolist() == [[0.0, 1.0, 1.0, 1.0, 0.0]]
    p_dev = episode_deviation(d)
    assert to_numpy(p_dev).tolist() == [3.0]

    actions = to_backend(backend, np.array([[action_names.index(m) for m in moves]]))
    p_unused = unused_action_coverage(actions, len(action_names), c_unused=5.0)
    assert to_numpy(p_unused).tolist() == [10.0]
    assert [n for n in action_names if n not in set(moves)] == ["up", "left"]

    p_total = direction_penalty(p_dev, p_unused, omega_dev=0.7, omega_unused=0.3)
    assert_backend(p_total, backend)
    assert to_numpy(p_total).item() == pytest.approx(5.1, rel=1e-12, abs=0)

    # The same number through the per-step shares (forward episode, ω_F = 1): the coverage
    # term lands on the last step and the shares sum to P_total.
    p_t = per_step_shares(
        d,
        None,
        p_unused,
        to_backend(backend, np.array([False])),
        to_backend(backend, np.array([5])),
        omega_dev=0.7,
        omega_unused=0.3,
        omega_f=1.0,
        omega_r=1.0,
    )
    assert to_numpy(p_t)[0].tolist() == pytest.approx([0.0, 0.7, 0.7, 0.7, 3.0], abs=1e-12)
    assert to_numpy(p_t).sum() == pytest.approx(5.1, rel=1e-12, abs=0)


def test_doc_examples() -> None:
    """Every worked example in the module's docstrings holds."""
    result = doctest.testmod(penalties, raise_on_error=False, verbose=False)
    assert result.attempted > 10
    assert result.failed == 0


# --------------------------------------------------------------------------------------------
# Property tests against the loop references
# --------------------------------------------------------------------------------------------


@PROPERTY
@given(data=st.data())
def test_deviation_matches_loop(data: st.DataObject) -> None:
    backend = data.draw(st.sampled_from(BACKENDS))
    B, T = data.draw(batch_dims())
    feat = data.draw(st.lists(st.integers(0, 3), min_size=1, max_size=2))
    shape = (B, T, *feat)
    s = data.draw(float_array(shape))
    # Mostly-zero offsets make distances hit the thresholds exactly (strict ">" is tested).
    s_ref = s - data.draw(hnp.arrays(np.float64, shape, elements=deltas))
    norm = data.draw(st.sampled_from(["squared", "l2"]))
    threshold = data.draw(st.none() | st.sampled_from([0.0, 0.25, 0.5, 1.0, 1.3, 3.0]))
    mask = data.draw(optional_mask((B, T)))

    out = deviation_per_step(
        to_backend(backend, s),
        to_backend(backend, s_ref),
        norm=norm,
        threshold=threshold,
        mask=None if mask is None else to_backend(backend, mask),
    )
    assert_backend(out, backend)
    assert tuple(out.shape) == (B, T)
    expected = loop_deviation(s, s_ref, norm, threshold, mask)
    np.testing.assert_allclose(to_numpy(out), np.array(expected).reshape(B, T), rtol=1e-12)


@PROPERTY
@given(data=st.data())
def test_episode_deviation_matches_loop(data: st.DataObject) -> None:
    backend = data.draw(st.sampled_from(BACKENDS))
    B, T = data.draw(batch_dims())
    d = np.abs(data.draw(float_array((B, T))))
    reduce = data.draw(st.sampled_from(["sum", "mean"]))
    mask = data.draw(optional_mask((B, T)))
    out = episode_deviation(
        to_backend(backend, d),
        reduce=reduce,
        mask=None if mask is None else to_backend(backend, mask),
    )
    assert_backend(out, backend)
    assert tuple(out.shape) == (B,)
    assert not np.isnan(to_numpy(out)).any()
    np.testing.assert_allclose(to_numpy(out), loop_episode(d, reduce, mask), rtol=1e-12)


@PROPERTY
@given(data=st.data())
def test_coverage_matches_loop(data: st.DataObject) -> None:
    backend = data.draw(st.sampled_from(BACKENDS))
    B, T = data.draw(batch_dims())
    num_actions = data.draw(st.integers(1, 6))
    mask = data.draw(optional_mask((B, T)))
    # Padding steps may hold any id (here -1 or num_actions); they must be ignored.
    actions = data.draw(int_array((B, T), 0, num_actions - 1))
    if mask is not None:
        junk = data.draw(int_array((B, T), -1, num_actions))
        actions = np.where(mask, actions, junk)
    c = data.draw(weights)
    out = unused_action_coverage(
        to_backend(backend, actions),
        num_actions,
        c_unused=c,
        mask=None if mask is None else to_backend(backend, mask),
    )
    assert_backend(out, backend)
    assert tuple(out.shape) == (B,)
    np.testing.assert_allclose(to_numpy(out), loop_coverage(actions, num_actions, c, mask))


@PROPERTY
@given(data=st.data())
def test_off_reference_discrete_matches_loop(data: st.DataObject) -> None:
    backend = data.draw(st.sampled_from(BACKENDS))
    B, T = data.draw(batch_dims())
    n_act = data.draw(st.integers(1, 5))
    actions = data.draw(int_array((B, T), 0, n_act - 1))
    optimal = data.draw(bool_array((B, T, n_act)))
    mask = data.draw(optional_mask((B, T)))
    c = data.draw(weights)
    out = unused_action_off_reference_discrete(
        to_backend(backend, actions),
        to_backend(backend, optimal),
        c_unused=c,
        mask=None if mask is None else to_backend(backend, mask),
    )
    assert_backend(out, backend)
    expected = [
        [c * (not optimal[b, t, actions[b, t]]) if is_valid(mask, b, t) else 0.0 for t in range(T)]
        for b in range(B)
    ]
    np.testing.assert_allclose(to_numpy(out), np.array(expected).reshape(B, T))


@PROPERTY
@given(data=st.data())
def test_off_reference_continuous_matches_loop(data: st.DataObject) -> None:
    backend = data.draw(st.sampled_from(BACKENDS))
    B, T = data.draw(batch_dims())
    dims = data.draw(st.lists(st.integers(0, 3), min_size=1, max_size=2))
    a = data.draw(float_array((B, T, *dims)))
    a_ref = data.draw(float_array((B, T, *dims)))
    tol = data.draw(st.sampled_from([0.0, 0.25, 0.6, 1.0, 2.0]))
    c = data.draw(weights)
    mask = data.draw(optional_mask((B, T)))
    out = unused_action_off_reference_continuous(
        to_backend(backend, a),
        to_backend(backend, a_ref),
        c_unused=c,
        tol=tol,
        mask=None if mask is None else to_backend(backend, mask),
    )
    assert_backend(out, backend)
    expected = []
    for b in range(B):
        row = []
        for t in range(T):
            gaps = [abs(x - y) for x, y in zip(a[b, t].ravel(), a_ref[b, t].ravel(), strict=True)]
            off = max(gaps, default=0.0) > tol
            row.append(c * off if is_valid(mask, b, t) else 0.0)
        expected.append(row)
    np.testing.assert_allclose(to_numpy(out), np.array(expected).reshape(B, T))


@PROPERTY
@given(data=st.data())
def test_per_step_shares_sum_to_episode_total(data: st.DataObject) -> None:
    """Σ_t p_t = ω_D (ω_dev P_dev + ω_unused (Σ_t u_t + C)); coverage on the last valid step."""
    backend = data.draw(st.sampled_from(BACKENDS))
    B, T = data.draw(batch_dims())
    dev = np.abs(data.draw(float_array((B, T))))
    unused = data.draw(st.none() | float_array((B, T)).map(np.abs))
    use_lengths = data.draw(st.booleans())
    if use_lengths:
        lengths = np.array(data.draw(st.lists(st.integers(0, T), min_size=B, max_size=B)))
        valid = np.arange(T)[None, :] < lengths.reshape(B, 1)
        valid_arg: np.ndarray = lengths.astype(np.int64)
    else:
        valid = data.draw(bool_array((B, T)))
        valid_arg = valid
    coverage = data.draw(st.none() | float_array((B,)).map(np.abs))
    if coverage is not None:  # an episode with no valid step cannot carry a coverage term
        coverage = np.where(valid.any(axis=1), coverage, 0.0)
    is_reverse = data.draw(bool_array((B,)))
    w = {k: data.draw(weights) for k in ("omega_dev", "omega_unused", "omega_f", "omega_r")}
    dev_reduce = data.draw(st.sampled_from(["sum", "mean"]))

    p = per_step_shares(
        to_backend(backend, dev),
        None if unused is None else to_backend(backend, unused),
        None if coverage is None else to_backend(backend, coverage),
        to_backend(backend, is_reverse),
        to_backend(backend, valid_arg),
        dev_reduce=dev_reduce,
        **w,
    )
    assert_backend(p, backend)
    p_np = to_numpy(p)
    assert p_np.shape == (B, T)
    assert (p_np[~valid] == 0).all()

    # Episode totals, composed from the episode-level functions.
    p_dev = episode_deviation(dev, reduce=dev_reduce, mask=valid)
    p_unused = np.zeros(B)
    if unused is not None:
        p_unused = p_unused + episode_deviation(unused, mask=valid)
    if coverage is not None:
        p_unused = p_unused + coverage
    p_dir = direction_penalty(
        p_dev, p_unused, omega_dev=w["omega_dev"], omega_unused=w["omega_unused"]
    )
    totals = bidirectional_total(p_dir, is_reverse, omega_f=w["omega_f"], omega_r=w["omega_r"])
    np.testing.assert_allclose(p_np.sum(axis=1), totals, rtol=1e-12, atol=1e-12)

    # Element-wise loop reference.
    for b in range(B):
        steps = [t for t in range(T) if valid[b, t]]
        w_d = w["omega_r"] if is_reverse[b] else w["omega_f"]
        for t in range(T):
            if not valid[b, t]:
                continue
            d_t = dev[b, t] / (len(steps) if dev_reduce == "mean" else 1)
            u_t = 0.0 if unused is None else unused[b, t]
            if coverage is not None and t == steps[-1]:
                u_t += coverage[b]
            expected = w_d * (w["omega_dev"] * d_t + w["omega_unused"] * u_t)
            assert p_np[b, t] == pytest.approx(expected, rel=1e-12, abs=1e-12)


@PROPERTY
@given(data=st.data())
def test_adjusted_rewards_matches_loop(data: st.DataObject) -> None:
    backend = data.draw(st.sampled_from(BACKENDS))
    B, T = data.draw(batch_dims())
    r = data.draw(float_array((B, T)))
    p = data.draw(float_array((B, T)))
    rho = data.draw(weights)
    out = adjusted_rewards(to_backend(backend, r), to_backend(backend, p), rho=rho)
    assert_backend(out, backend)
    expected = [[r[b, t] - rho * p[b, t] for t in range(T)] for b in range(B)]
    np.testing.assert_allclose(to_numpy(out), np.array(expected).reshape(B, T), rtol=1e-12)


@PROPERTY
@given(data=st.data())
def test_bidirectional_total_and_total_penalty(data: st.DataObject) -> None:
    backend = data.draw(st.sampled_from(BACKENDS))
    B, T = data.draw(batch_dims())
    per_step = data.draw(st.booleans())
    p = data.draw(float_array((B, T) if per_step else (B,)))
    is_reverse = data.draw(bool_array((B,)))
    w_f, w_r = data.draw(weights), data.draw(weights)
    out = bidirectional_total(
        to_backend(backend, p), to_backend(backend, is_reverse), omega_f=w_f, omega_r=w_r
    )
    assert_backend(out, backend)
    for b in range(B):
        w = w_r if is_reverse[b] else w_f
        np.testing.assert_allclose(to_numpy(out)[b], w * p[b], rtol=1e-12)
    # The batch sum equals the paper's ω_F·P_F + ω_R·P_R with P_D summed per direction.
    p_ep = p if not per_step else p.sum(axis=1)
    p_f, p_r = np.array(p_ep[~is_reverse].sum()), np.array(p_ep[is_reverse].sum())
    literal = total_penalty(p_f, p_r, omega_f=w_f, omega_r=w_r)
    assert to_numpy(out).sum() == pytest.approx(float(literal), rel=1e-9, abs=1e-9)


def loop_kl_categorical(lp: np.ndarray, lq: np.ndarray) -> list[float]:
    out = []
    for row_p, row_q in zip(lp.tolist(), lq.tolist(), strict=True):
        zp = math.log(sum(math.exp(x) for x in row_p))
        zq = math.log(sum(math.exp(x) for x in row_q))
        out.append(
            sum(math.exp(x - zp) * ((x - zp) - (y - zq)) for x, y in zip(row_p, row_q, strict=True))
        )
    return out


def loop_kl_gaussian(mp: Any, sp: Any, mq: Any, sq: Any) -> list[float]:
    out = []
    for rows in zip(mp.tolist(), sp.tolist(), mq.tolist(), sq.tolist(), strict=True):
        kl = 0.0
        for m1, ls1, m2, ls2 in zip(*rows, strict=True):
            v1, v2 = math.exp(2 * ls1), math.exp(2 * ls2)
            kl += ls2 - ls1 + (v1 + (m1 - m2) ** 2) / (2 * v2) - 0.5
        out.append(kl)
    return out


@PROPERTY
@given(data=st.data())
def test_kl_matches_loop(data: st.DataObject) -> None:
    backend = data.draw(st.sampled_from(BACKENDS))
    B, A = data.draw(st.integers(1, 4)), data.draw(st.integers(1, 5))
    lp, lq = data.draw(float_array((B, A))), data.draw(float_array((B, A)))
    out = kl_categorical(to_backend(backend, lp), to_backend(backend, lq))
    assert_backend(out, backend)
    assert tuple(out.shape) == (B,)
    np.testing.assert_allclose(to_numpy(out), loop_kl_categorical(lp, lq), rtol=1e-9, atol=1e-12)

    mp, mq = data.draw(float_array((B, A))), data.draw(float_array((B, A)))
    sp, sq = data.draw(float_array((B, A))) / 4, data.draw(float_array((B, A))) / 4
    out = kl_diag_gaussian(*(to_backend(backend, x) for x in (mp, sp, mq, sq)))
    assert_backend(out, backend)
    np.testing.assert_allclose(to_numpy(out), loop_kl_gaussian(mp, sp, mq, sq), rtol=1e-9)


def test_kl_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    lp, lq = torch.randn(5, 3, 4, generator=g), torch.randn(5, 3, 4, generator=g)
    dist = torch.distributions
    expected = dist.kl_divergence(dist.Categorical(logits=lp), dist.Categorical(logits=lq))
    torch.testing.assert_close(kl_categorical(lp, lq), expected)
    np.testing.assert_allclose(kl_categorical(lp.numpy(), lq.numpy()), expected, rtol=1e-5)

    mp, mq, sp, sq = (torch.randn(5, 3, 4, generator=g) for _ in range(4))
    expected_g = dist.kl_divergence(dist.Normal(mp, sp.exp()), dist.Normal(mq, sq.exp())).sum(-1)
    torch.testing.assert_close(kl_diag_gaussian(mp, sp, mq, sq), expected_g)


# --------------------------------------------------------------------------------------------
# Numerical stability, autograd, dtype and device
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_kl_categorical_stable_for_extreme_logits(backend: str) -> None:
    lp = to_backend(backend, np.array([[1000.0, -1000.0, 0.0], [0.0, -np.inf, 1.0]]))
    lq = to_backend(backend, np.array([[999.0, 1000.0, 0.0], [1.0, 0.0, -np.inf]]))
    out = to_numpy(kl_categorical(lp, lq))
    # π ≈ one-hot on a=0; log π_target(0) = 999 − logsumexp(999, 1000, 0) = −1 − log(1 + e⁻¹).
    assert out[0] == pytest.approx(1.0 + math.log1p(math.exp(-1.0)), rel=1e-12)
    assert math.isinf(out[1])  # π(a=2) > 0 = π_target(a=2)
    same = to_numpy(kl_categorical(lp[:1], lp[:1]))
    assert same.tolist() == [0.0]


def test_kl_categorical_gradient_is_finite_with_masked_logits() -> None:
    lp = torch.tensor([[0.0, -math.inf, 2.0]], requires_grad=True)
    lq = torch.tensor([[1.0, 0.5, 0.0]])
    kl_categorical(lp, lq).sum().backward()
    assert lp.grad is not None
    assert torch.isfinite(lp.grad).all()


@pytest.mark.parametrize("norm", ["squared", "l2"])
def test_deviation_autograd(norm: str) -> None:
    s = torch.tensor([[[1.0, 1.0], [2.0, 1.0], [3.0, 5.0]]], dtype=torch.float64)
    s.requires_grad_(True)
    s_ref = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [0.0, 1.0]]], dtype=torch.float64)
    d = deviation_per_step(s, s_ref, norm=norm)
    assert d.requires_grad
    d.sum().backward()
    assert s.grad is not None
    diff = (s - s_ref).detach()
    if norm == "squared":
        expected = 2 * diff
    else:  # (s − s*) / ||s − s*||, and 0 (not NaN) where the distance is 0
        dist = diff.norm(dim=-1, keepdim=True)
        expected = torch.where(dist > 0, diff / dist.clamp_min(1e-300), 0.0)
    torch.testing.assert_close(s.grad, expected)
    assert torch.autograd.gradcheck(
        lambda x: deviation_per_step(x, s_ref[:, 1:], norm=norm),
        (s.detach()[:, 1:].requires_grad_(),),
    )


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_dtype_and_device_preserved(device: str, dtype: torch.dtype) -> None:
    s = torch.rand(2, 3, 4, dtype=dtype, device=device)
    s_ref = np.zeros((2, 3, 4))  # a numpy reference is moved to s's backend, device, dtype
    mask = np.array([[True, True, False], [True, False, False]])
    d = deviation_per_step(s, s_ref, norm="l2", threshold=0.1, mask=mask)
    assert (d.dtype, d.device.type) == (dtype, device)
    ep = episode_deviation(d, reduce="mean", mask=mask)
    assert (ep.dtype, ep.device.type) == (dtype, device)
    p = per_step_shares(
        d,
        d,
        ep,
        torch.tensor([False, True]),
        torch.tensor([2, 1]),
        omega_dev=0.7,
        omega_unused=0.3,
        omega_f=1.0,
        omega_r=0.5,
    )
    assert (p.dtype, p.device.type) == (dtype, device)
    r = adjusted_rewards(torch.zeros(2, 3, dtype=dtype, device=device), p, rho=0.1)
    assert (r.dtype, r.device.type) == (dtype, device)
    a = torch.rand(2, 3, 2, dtype=dtype, device=device)
    u = unused_action_off_reference_continuous(a, a + 1, c_unused=1.0, tol=0.5)
    assert (u.dtype, u.device.type) == (dtype, device)
    cov = unused_action_coverage(torch.zeros(2, 3, dtype=torch.long, device=device), 3, c_unused=1)
    assert cov.device.type == device
    assert cov.dtype == torch.get_default_dtype()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("norm", ["squared", "l2"])
def test_threshold_is_strict_and_uses_l2_distance(backend: str, norm: str) -> None:
    """1(||s_t − s*_t||₂ > h): a distance equal to h is not penalised, whatever the norm."""
    s = to_backend(backend, np.array([[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]]))
    s_ref = to_backend(backend, np.array([[[2.0, 0.0], [3.0, 4.0], [0.0, 0.5]]]))  # 2, 5, 0.5
    out = to_numpy(deviation_per_step(s, s_ref, norm=norm, threshold=2.0))
    assert out.tolist() == ([[0.0, 25.0, 0.0]] if norm == "squared" else [[0.0, 5.0, 0.0]])
    # h = 2 on the L2 distance, not on the squared one (4 > 2 would have counted step 0).
    out = to_numpy(deviation_per_step(s, s_ref, norm=norm, threshold=1.9))
    assert out.tolist() == ([[4.0, 25.0, 0.0]] if norm == "squared" else [[2.0, 5.0, 0.0]])


def test_integer_states_give_float_output() -> None:
    ints = np.array([[[1, 1], [2, 1]]])
    assert deviation_per_step(ints, ints + 1).dtype == np.float64
    out = deviation_per_step(torch.as_tensor(ints), torch.as_tensor(ints + 1))
    assert out.dtype == torch.get_default_dtype()
    assert out.tolist() == [[2.0, 2.0]]


def test_episode_without_valid_steps_gives_zero_not_nan() -> None:
    d = np.array([[1.0, 2.0], [3.0, 4.0]])
    mask = np.array([[False, False], [True, False]])
    assert episode_deviation(d, reduce="mean", mask=mask).tolist() == [0.0, 3.0]
    assert episode_deviation(np.zeros((2, 0)), reduce="mean").tolist() == [0.0, 0.0]


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_shape_mismatch_names_both_shapes(backend: str) -> None:
    a = to_backend(backend, np.zeros((2, 3, 4)))
    b = to_backend(backend, np.zeros((2, 3, 5)))
    x2, x3 = to_backend(backend, np.zeros(2)), to_backend(backend, np.zeros(3))
    with pytest.raises(ValueError, match=re.escape("states (2, 3, 4) and reference (2, 3, 5)")):
        deviation_per_step(a, b)
    with pytest.raises(ValueError, match=re.escape("(2, 3, 4) and reference_actions (2, 3, 5)")):
        unused_action_off_reference_continuous(a, b, c_unused=1.0, tol=0.1)
    with pytest.raises(ValueError, match=re.escape("rewards (2, 3) and per_step_penalty (2, 4)")):
        adjusted_rewards(a[..., 0], to_backend(backend, np.zeros((2, 4))), rho=1)
    with pytest.raises(ValueError, match=re.escape("p_dev (2,) and p_unused (3,)")):
        direction_penalty(x2, x3, omega_dev=1, omega_unused=1)
    with pytest.raises(ValueError, match=re.escape("p_forward (2,) and p_reverse (3,)")):
        total_penalty(x2, x3, omega_f=1, omega_r=1)
    with pytest.raises(ValueError, match=re.escape("logits_p (2, 3, 4) and logits_q (2, 3, 5)")):
        kl_categorical(a, b)
    with pytest.raises(ValueError, match=r"mean_p .* and log_std_q"):
        kl_diag_gaussian(a, a, a, b)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_shapes_and_masks(backend: str) -> None:
    s = to_backend(backend, np.zeros((2, 3, 1)))
    with pytest.raises(ValueError, match=r"states must have shape \[B, T, F...\]"):
        deviation_per_step(s[..., 0], s[..., 0])
    with pytest.raises(ValueError, match=re.escape("mask must have shape [B, T] = (2, 3)")):
        deviation_per_step(s, s, mask=to_backend(backend, np.ones((3, 2), dtype=bool)))
    with pytest.raises(ValueError, match="mask must be boolean"):
        deviation_per_step(s, s, mask=to_backend(backend, np.ones((2, 3))))
    with pytest.raises(ValueError, match="per_step must have shape"):
        episode_deviation(s)
    with pytest.raises(ValueError, match=re.escape("is_reverse must have shape [B] = (2,)")):
        bidirectional_total(s[..., 0], to_backend(backend, np.array([True])), omega_f=1, omega_r=1)
    with pytest.raises(ValueError, match="is_reverse must be boolean"):
        bidirectional_total(s[:, 0, 0], to_backend(backend, np.array([0, 1])), omega_f=1, omega_r=1)
    with pytest.raises(ValueError, match="numpy array or a torch tensor, got list"):
        deviation_per_step([[[0.0]]], s)  # type: ignore[type-var]


@pytest.mark.parametrize("backend", BACKENDS)
def test_unknown_names_list_valid_ones(backend: str) -> None:
    s = to_backend(backend, np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match="unknown norm 'l1'; valid: 'squared', 'l2'"):
        deviation_per_step(s, s, norm="l1")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown reduce 'max'; valid: 'sum', 'mean'"):
        episode_deviation(s[..., 0], reduce="max")  # type: ignore[arg-type]


@pytest.mark.parametrize("backend", BACKENDS)
def test_discrete_action_errors(backend: str) -> None:
    with pytest.raises(ValueError, match=r"only defined for discrete action sets.*off_reference"):
        unused_action_coverage(to_backend(backend, np.zeros((1, 3))), 4, c_unused=1.0)
    with pytest.raises(ValueError, match="must be integer action ids"):
        unused_action_coverage(to_backend(backend, np.zeros((1, 3), dtype=bool)), 4, c_unused=1.0)
    with pytest.raises(
        ValueError, match=re.escape("in [0, 3] (num_actions=4), got 4 at episode 1")
    ):
        unused_action_coverage(to_backend(backend, np.array([[0, 1], [2, 4]])), 4, c_unused=1.0)
    with pytest.raises(ValueError, match="got -1 at episode 0, step 1"):
        unused_action_coverage(to_backend(backend, np.array([[0, -1]])), 4, c_unused=1.0)
    with pytest.raises(ValueError, match="num_actions must be an integer >= 1, got 0"):
        unused_action_coverage(to_backend(backend, np.array([[0]])), 0, c_unused=1.0)
    actions = to_backend(backend, np.array([[0, 3]]))
    optimal = to_backend(backend, np.ones((1, 2, 3), dtype=bool))
    with pytest.raises(ValueError, match=re.escape("in [0, 2] (num_actions=3), got 3")):
        unused_action_off_reference_discrete(actions, optimal, c_unused=1.0)
    with pytest.raises(ValueError, match=re.escape("optimal_mask (1, 3, 3) and actions (1, 2)")):
        unused_action_off_reference_discrete(
            actions, to_backend(backend, np.ones((1, 3, 3), dtype=bool)), c_unused=1.0
        )
    with pytest.raises(ValueError, match="optimal_mask must be boolean"):
        unused_action_off_reference_discrete(
            actions, to_backend(backend, np.ones((1, 2, 4))), c_unused=1.0
        )
    with pytest.raises(ValueError, match="only defined for discrete action sets"):
        unused_action_off_reference_discrete(
            to_backend(backend, np.zeros((1, 2))), optimal, c_unused=1.0
        )


def test_lost_coverage_and_bad_lengths_raise() -> None:
    d = np.zeros((2, 3))
    rev = np.array([False, False])
    w = {"omega_dev": 1.0, "omega_unused": 1.0, "omega_f": 1.0, "omega_r": 1.0}
    with pytest.raises(ValueError, match=re.escape("without valid steps [1]")):
        per_step_shares(d, None, np.array([1.0, 2.0]), rev, np.array([3, 0]), **w)
    with pytest.raises(ValueError, match=re.escape("lengths must lie in [0, T=3], got [4, 0]")):
        per_step_shares(d, None, None, rev, np.array([4, 0]), **w)
    with pytest.raises(ValueError, match="integer episode lengths"):
        per_step_shares(d, None, None, rev, np.array([1.0, 2.0]), **w)
    with pytest.raises(ValueError, match=re.escape("coverage_per_episode must have shape [B]")):
        per_step_shares(d, None, np.zeros(3), rev, np.array([3, 3]), **w)
    with pytest.raises(ValueError, match=re.escape("unused_per_step (2, 2) and dev_per_step")):
        per_step_shares(d, np.zeros((2, 2)), None, rev, np.array([3, 3]), **w)


NEGATIVE_CASES: list[tuple[str, Callable[[float], object]]] = [
    (
        "threshold",
        lambda v: deviation_per_step(np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), threshold=v),
    ),
    ("c_unused", lambda v: unused_action_coverage(np.zeros((1, 1), dtype=int), 2, c_unused=v)),
    (
        "c_unused",
        lambda v: unused_action_off_reference_discrete(
            np.zeros((1, 1), dtype=int), np.ones((1, 1, 2), dtype=bool), c_unused=v
        ),
    ),
    (
        "tol",
        lambda v: unused_action_off_reference_continuous(
            np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), c_unused=1.0, tol=v
        ),
    ),
    (
        "omega_dev",
        lambda v: direction_penalty(np.zeros(1), np.zeros(1), omega_dev=v, omega_unused=1),
    ),
    (
        "omega_unused",
        lambda v: direction_penalty(np.zeros(1), np.zeros(1), omega_dev=1, omega_unused=v),
    ),
    (
        "omega_f",
        lambda v: bidirectional_total(np.zeros(1), np.array([False]), omega_f=v, omega_r=1),
    ),
    ("omega_r", lambda v: total_penalty(np.zeros(1), np.zeros(1), omega_f=1, omega_r=v)),
    (
        "omega_r",
        lambda v: per_step_shares(
            np.zeros((1, 1)),
            None,
            None,
            np.array([True]),
            np.array([1]),
            omega_dev=1,
            omega_unused=1,
            omega_f=1,
            omega_r=v,
        ),
    ),
    ("rho", lambda v: adjusted_rewards(np.zeros(1), np.zeros(1), rho=v)),
]


@pytest.mark.parametrize(("name", "call"), NEGATIVE_CASES, ids=[n for n, _ in NEGATIVE_CASES])
@pytest.mark.parametrize("value", [-0.5, math.nan, math.inf])
def test_bad_scalar_arguments_are_named(
    name: str, call: Callable[[float], object], value: float
) -> None:
    with pytest.raises(ValueError, match=rf"^{name} must be a finite number >= 0, got {value!r}$"):
        call(value)


# --------------------------------------------------------------------------------------------
# Single-step functions equal the batched ones (they exist only for per-step speed).
# --------------------------------------------------------------------------------------------

QUARTERS = st.integers(-12, 12).map(lambda k: k / 4)


@PROPERTY
@given(
    state=st.lists(QUARTERS, min_size=3, max_size=3),
    reference=st.lists(QUARTERS, min_size=3, max_size=3),
    norm=st.sampled_from(["squared", "l2"]),
    threshold=st.one_of(st.none(), st.sampled_from([0.0, 0.5, 1.0, 2.0])),
)
def test_step_deviation_equals_batched(
    state: list[float], reference: list[float], norm: str, threshold: float | None
) -> None:
    s, r = np.array(state), np.array(reference)
    batched = deviation_per_step(s[None, None], r[None, None], norm=norm, threshold=threshold)  # type: ignore[arg-type]
    assert penalties.step_deviation(s, r, norm=norm, threshold=threshold) == pytest.approx(  # type: ignore[arg-type]
        float(batched[0, 0])
    )


@PROPERTY
@given(
    dev=st.floats(0, 50),
    unused_taken=st.booleans(),
    action=st.integers(0, 7),
    is_reverse=st.booleans(),
    weights=st.tuples(*[st.floats(0, 2)] * 5),
)
def test_step_penalty_equals_batched(
    dev: float,
    unused_taken: bool,
    action: int,
    is_reverse: bool,
    weights: tuple[float, float, float, float, float],
) -> None:
    w_dev, w_unused, w_f, w_r, c_unused = weights
    optimal = np.zeros(8, dtype=bool)
    optimal[action] = not unused_taken
    unused = penalties.step_unused_off_reference(action, optimal, c_unused=c_unused)
    batched_unused = unused_action_off_reference_discrete(
        np.array([[action]]), optimal[None, None], c_unused=c_unused
    )
    assert unused == pytest.approx(float(batched_unused[0, 0]))
    step_weights = penalties.StepPenaltyWeights(
        omega_dev=w_dev, omega_unused=w_unused, omega_f=w_f, omega_r=w_r, c_unused=c_unused
    )
    got = penalties.step_penalty(dev, unused, is_reverse=is_reverse, weights=step_weights)
    expected = per_step_shares(
        np.array([[dev]]),
        np.array([[unused]]),
        None,
        np.array([is_reverse]),
        np.array([1]),
        omega_dev=w_dev,
        omega_unused=w_unused,
        omega_f=w_f,
        omega_r=w_r,
    )
    assert got == pytest.approx(float(expected[0, 0]))


def test_step_weights_reject_negative_values() -> None:
    with pytest.raises(ValueError, match="omega_r must be a finite number >= 0"):
        penalties.StepPenaltyWeights(omega_dev=1, omega_unused=1, omega_f=1, omega_r=-1)


@PROPERTY
@given(
    action=st.lists(QUARTERS, min_size=2, max_size=2),
    reference=st.lists(QUARTERS, min_size=2, max_size=2),
    tol=st.sampled_from([0.0, 0.25, 0.5, 1.0]),
    c_unused=st.floats(0, 5),
)
def test_step_continuous_off_reference_equals_batched(
    action: list[float], reference: list[float], tol: float, c_unused: float
) -> None:
    a, a_ref = np.array(action), np.array(reference)
    batched = unused_action_off_reference_continuous(
        a[None, None], a_ref[None, None], c_unused=c_unused, tol=tol
    )
    got = penalties.step_unused_off_reference_continuous(a, a_ref, c_unused=c_unused, tol=tol)
    assert got == float(batched[0, 0])


@PROPERTY
@given(reward=st.floats(-10, 10), penalty=st.floats(0, 50), rho=st.floats(0, 2))
def test_step_adjusted_reward_equals_batched(reward: float, penalty: float, rho: float) -> None:
    batched = adjusted_rewards(np.array([[reward]]), np.array([[penalty]]), rho=rho)
    assert penalties.step_adjusted_reward(reward, penalty, rho=rho) == float(batched[0, 0])
