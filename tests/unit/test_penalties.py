"""Unit tests for bidirpen_ray.penalties: the paper's example, loop references, errors.

The property tests compare each vectorised function with a plain-Python loop over episodes
and steps (TorchRL style), on random shapes, values and masks. Values are multiples of 1/4 in a
small range, so squared distances are exact in float64 and the threshold comparison cannot
differ between the loop and the vectorised code by rounding. The sampled-data functions are
numpy; the learner's terms (SAC's §VI.E policy term, Diffusion Policy's surrogate) are torch and
are tested with hand-computed values and gradients.
"""

from __future__ import annotations

import doctest
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypedDict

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
    expected_unused_action_off_reference,
    per_step_shares,
    smooth_unused_action_off_reference_continuous,
    unused_action_coverage,
    unused_action_off_reference_continuous,
    unused_action_off_reference_discrete,
)

PROPERTY = settings(max_examples=100, deadline=None)
NORMS: tuple[penalties.Norm, ...] = ("squared", "l2")
REDUCES: tuple[penalties.Reduce, ...] = ("sum", "mean")


class ShareWeights(TypedDict):
    """The four weights of :func:`per_step_shares`."""

    omega_dev: float
    omega_unused: float
    omega_f: float
    omega_r: float


ONES = ShareWeights(omega_dev=1.0, omega_unused=1.0, omega_f=1.0, omega_r=1.0)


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


@pytest.mark.parametrize("reading", [READING_5, READING_4], ids=["5-actions", "4-actions"])
def test_paper_numerical_example(reading: tuple[tuple[str, ...], list[str]]) -> None:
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

    states = np.array([ACTUAL], dtype=np.float64)
    optimal = np.array([OPTIMAL], dtype=np.float64)
    d = deviation_per_step(states, optimal, norm="squared")
    assert d.tolist() == [[0.0, 1.0, 1.0, 1.0, 0.0]]
    p_dev = episode_deviation(d)
    assert p_dev.tolist() == [3.0]

    actions = np.array([[action_names.index(m) for m in moves]])
    p_unused = unused_action_coverage(actions, len(action_names), c_unused=5.0)
    assert p_unused.tolist() == [10.0]
    assert [n for n in action_names if n not in set(moves)] == ["up", "left"]

    # The learner's form of the combined penalty (SAC's policy term builds on it).
    p_total = direction_penalty(
        torch.as_tensor(p_dev), torch.as_tensor(p_unused), omega_dev=0.7, omega_unused=0.3
    )
    assert p_total.item() == pytest.approx(5.1, rel=1e-12, abs=0)

    # The same number through the per-step shares (forward episode, ω_F = 1): the coverage
    # term lands on the last step and the shares sum to P_total.
    p_t = per_step_shares(
        d,
        None,
        p_unused,
        np.array([False]),
        np.array([5]),
        omega_dev=0.7,
        omega_unused=0.3,
        omega_f=1.0,
        omega_r=1.0,
    )
    assert p_t[0].tolist() == pytest.approx([0.0, 0.7, 0.7, 0.7, 3.0], abs=1e-12)
    assert p_t.sum() == pytest.approx(5.1, rel=1e-12, abs=0)


def test_doc_examples() -> None:
    """Every worked example in the module's docstrings holds."""
    result = doctest.testmod(penalties, raise_on_error=False, verbose=False)
    assert result.attempted > 10
    assert result.failed == 0


# --------------------------------------------------------------------------------------------
# Property tests against the loop references (the sampled-data functions, numpy)
# --------------------------------------------------------------------------------------------


@PROPERTY
@given(data=st.data())
def test_deviation_matches_loop(data: st.DataObject) -> None:
    B, T = data.draw(batch_dims())
    feat = data.draw(st.lists(st.integers(0, 3), min_size=1, max_size=2))
    shape = (B, T, *feat)
    s = data.draw(float_array(shape))
    # Mostly-zero offsets make distances hit the thresholds exactly (strict ">" is tested).
    s_ref = s - data.draw(hnp.arrays(np.float64, shape, elements=deltas))
    norm = data.draw(st.sampled_from(NORMS))
    threshold = data.draw(st.none() | st.sampled_from([0.0, 0.25, 0.5, 1.0, 1.3, 3.0]))
    mask = data.draw(optional_mask((B, T)))

    out = deviation_per_step(s, s_ref, norm=norm, threshold=threshold, mask=mask)
    assert isinstance(out, np.ndarray)
    assert out.shape == (B, T)
    expected = loop_deviation(s, s_ref, norm, threshold, mask)
    np.testing.assert_allclose(out, np.array(expected).reshape(B, T), rtol=1e-12)


@PROPERTY
@given(data=st.data())
def test_episode_deviation_matches_loop(data: st.DataObject) -> None:
    B, T = data.draw(batch_dims())
    d = np.abs(data.draw(float_array((B, T))))
    reduce = data.draw(st.sampled_from(REDUCES))
    mask = data.draw(optional_mask((B, T)))
    out = episode_deviation(d, reduce=reduce, mask=mask)
    assert out.shape == (B,)
    assert not np.isnan(out).any()
    np.testing.assert_allclose(out, loop_episode(d, reduce, mask), rtol=1e-12)


@PROPERTY
@given(data=st.data())
def test_coverage_matches_loop(data: st.DataObject) -> None:
    B, T = data.draw(batch_dims())
    num_actions = data.draw(st.integers(1, 6))
    mask = data.draw(optional_mask((B, T)))
    # Padding steps may hold any id (here -1 or num_actions); they must be ignored.
    actions = data.draw(int_array((B, T), 0, num_actions - 1))
    if mask is not None:
        junk = data.draw(int_array((B, T), -1, num_actions))
        actions = np.where(mask, actions, junk)
    c = data.draw(weights)
    out = unused_action_coverage(actions, num_actions, c_unused=c, mask=mask)
    assert out.shape == (B,)
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, loop_coverage(actions, num_actions, c, mask))


@PROPERTY
@given(data=st.data())
def test_off_reference_discrete_matches_loop(data: st.DataObject) -> None:
    B, T = data.draw(batch_dims())
    n_act = data.draw(st.integers(1, 5))
    actions = data.draw(int_array((B, T), 0, n_act - 1))
    optimal = data.draw(bool_array((B, T, n_act)))
    mask = data.draw(optional_mask((B, T)))
    c = data.draw(weights)
    out = unused_action_off_reference_discrete(actions, optimal, c_unused=c, mask=mask)
    expected = [
        [c * (not optimal[b, t, actions[b, t]]) if is_valid(mask, b, t) else 0.0 for t in range(T)]
        for b in range(B)
    ]
    np.testing.assert_allclose(out, np.array(expected).reshape(B, T))


@PROPERTY
@given(data=st.data())
def test_off_reference_continuous_matches_loop(data: st.DataObject) -> None:
    B, T = data.draw(batch_dims())
    dims = data.draw(st.lists(st.integers(0, 3), min_size=1, max_size=2))
    a = data.draw(float_array((B, T, *dims)))
    a_ref = data.draw(float_array((B, T, *dims)))
    tol = data.draw(st.sampled_from([0.0, 0.25, 0.6, 1.0, 2.0]))
    c = data.draw(weights)
    mask = data.draw(optional_mask((B, T)))
    out = unused_action_off_reference_continuous(a, a_ref, c_unused=c, tol=tol, mask=mask)
    expected = []
    for b in range(B):
        row = []
        for t in range(T):
            gaps = [abs(x - y) for x, y in zip(a[b, t].ravel(), a_ref[b, t].ravel(), strict=True)]
            off = max(gaps, default=0.0) > tol
            row.append(c * off if is_valid(mask, b, t) else 0.0)
        expected.append(row)
    np.testing.assert_allclose(out, np.array(expected).reshape(B, T))


@PROPERTY
@given(data=st.data())
def test_per_step_shares_sum_to_episode_total(data: st.DataObject) -> None:
    """Σ_t p_t = ω_D (ω_dev P_dev + ω_unused (Σ_t u_t + C)); coverage on the last valid step."""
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
    w = ShareWeights(
        omega_dev=data.draw(weights),
        omega_unused=data.draw(weights),
        omega_f=data.draw(weights),
        omega_r=data.draw(weights),
    )
    dev_reduce = data.draw(st.sampled_from(REDUCES))

    p = per_step_shares(dev, unused, coverage, is_reverse, valid_arg, dev_reduce=dev_reduce, **w)
    assert p.shape == (B, T)
    assert (p[~valid] == 0).all()

    # Episode totals, from the loop references: P_total's share of each episode (§III.C).
    p_dev = loop_episode(dev, dev_reduce, valid)
    p_unused = [0.0] * B if unused is None else loop_episode(unused, "sum", valid)
    for b in range(B):
        w_d = w["omega_r"] if is_reverse[b] else w["omega_f"]
        cov_b = 0.0 if coverage is None else coverage[b]
        total = w_d * (w["omega_dev"] * p_dev[b] + w["omega_unused"] * (p_unused[b] + cov_b))
        assert p[b].sum() == pytest.approx(total, rel=1e-12, abs=1e-12)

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
            assert p[b, t] == pytest.approx(expected, rel=1e-12, abs=1e-12)


@PROPERTY
@given(data=st.data())
def test_adjusted_rewards_matches_loop(data: st.DataObject) -> None:
    B, T = data.draw(batch_dims())
    r = data.draw(float_array((B, T)))
    p = data.draw(float_array((B, T)))
    rho = data.draw(weights)
    out = adjusted_rewards(r, p, rho=rho)
    expected = [[r[b, t] - rho * p[b, t] for t in range(T)] for b in range(B)]
    np.testing.assert_allclose(out, np.array(expected).reshape(B, T), rtol=1e-12)


@pytest.mark.parametrize("norm", NORMS)
def test_threshold_is_strict_and_uses_l2_distance(norm: penalties.Norm) -> None:
    """1(||s_t − s*_t||₂ > h): a distance equal to h is not penalised, whatever the norm."""
    s = np.array([[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    s_ref = np.array([[[2.0, 0.0], [3.0, 4.0], [0.0, 0.5]]])  # distances 2, 5, 0.5
    out = deviation_per_step(s, s_ref, norm=norm, threshold=2.0)
    assert out.tolist() == ([[0.0, 25.0, 0.0]] if norm == "squared" else [[0.0, 5.0, 0.0]])
    # h = 2 on the L2 distance, not on the squared one (4 > 2 would have counted step 0).
    out = deviation_per_step(s, s_ref, norm=norm, threshold=1.9)
    assert out.tolist() == ([[4.0, 25.0, 0.0]] if norm == "squared" else [[2.0, 5.0, 0.0]])


def test_integer_states_give_float64_and_float32_stays_float32() -> None:
    ints = np.array([[[1, 1], [2, 1]]])
    out = deviation_per_step(ints, ints + 1)
    assert out.dtype == np.float64
    assert out.tolist() == [[2.0, 2.0]]
    f32 = ints.astype(np.float32)
    assert deviation_per_step(f32, f32 + 1, norm="l2").dtype == np.float32
    assert unused_action_off_reference_continuous(f32, f32, c_unused=1, tol=0).dtype == np.float32


def test_episode_without_valid_steps_gives_zero_not_nan() -> None:
    d = np.array([[1.0, 2.0], [3.0, 4.0]])
    mask = np.array([[False, False], [True, False]])
    assert episode_deviation(d, reduce="mean", mask=mask).tolist() == [0.0, 3.0]
    assert episode_deviation(np.zeros((2, 0)), reduce="mean").tolist() == [0.0, 0.0]


def test_sampled_data_functions_refuse_tensors() -> None:
    """The numpy side names the conversion instead of computing in another backend."""
    t = torch.zeros(1, 2, 2)
    with pytest.raises(ValueError, match=r"states must be a numpy array, got Tensor.*\.numpy\(\)"):
        deviation_per_step(t, np.zeros((1, 2, 2)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="mask must be a numpy array"):
        deviation_per_step(
            np.zeros((1, 2, 2)),
            np.zeros((1, 2, 2)),
            mask=torch.ones(1, 2, dtype=torch.bool),  # type: ignore[arg-type]
        )
    with pytest.raises(ValueError, match="per_step_penalty must be a numpy array"):
        adjusted_rewards(np.zeros(2), torch.zeros(2), rho=0.1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="numpy array, got list"):
        deviation_per_step([[[0.0]]], np.zeros((1, 1, 1)))  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# The learner's differentiable terms (torch): hand-computed values and gradients
# --------------------------------------------------------------------------------------------


def test_expected_unused_value_and_gradient_by_hand() -> None:
    """C · Σ_a π(a) 1(a ∉ A*): π = (0.5, 0.25, 0.25), A* = {0}, C = 2 → 2 · 0.5 = 1; the
    gradient w.r.t. π(a) is C on the non-optimal actions and 0 on the optimal one."""
    probs = torch.tensor([[0.5, 0.25, 0.25], [0.1, 0.2, 0.7]], requires_grad=True)
    a_star = torch.tensor([[True, False, False], [False, True, True]])
    out = expected_unused_action_off_reference(probs, a_star, c_unused=2.0)
    torch.testing.assert_close(out, torch.tensor([1.0, 0.2]))
    out.sum().backward()
    assert probs.grad is not None
    torch.testing.assert_close(probs.grad, torch.tensor([[0.0, 2.0, 2.0], [2.0, 0.0, 0.0]]))
    # A policy that moves mass onto A* pays less.
    better = torch.tensor([[0.9, 0.05, 0.05]])
    assert expected_unused_action_off_reference(better, a_star[:1], c_unused=2.0).item() < 1.0


def test_direction_and_bidirectional_weights_by_hand() -> None:
    """P_D = 0.7 · P_dev + 0.3 · P_unused; forward episodes × ω_F, reverse × ω_R (§III.C)."""
    p_dev = torch.tensor([3.0, 1.0])
    p_unused = torch.tensor([10.0, 0.0], requires_grad=True)
    p_d = direction_penalty(p_dev, p_unused, omega_dev=0.7, omega_unused=0.3)
    torch.testing.assert_close(p_d, torch.tensor([5.1, 0.7]))
    total = bidirectional_total(p_d, torch.tensor([False, True]), omega_f=1.0, omega_r=0.5)
    torch.testing.assert_close(total, torch.tensor([5.1, 0.35]))
    total.sum().backward()
    assert p_unused.grad is not None
    torch.testing.assert_close(p_unused.grad, torch.tensor([0.3 * 1.0, 0.3 * 0.5]))
    # Per step ([B, T]): the episode's direction is broadcast over its steps.
    per_step = bidirectional_total(
        torch.tensor([[1.0, 2.0], [4.0, 8.0]]),
        torch.tensor([True, False]),
        omega_f=0.25,
        omega_r=2.0,
    )
    torch.testing.assert_close(per_step, torch.tensor([[2.0, 4.0], [1.0, 2.0]]))


@PROPERTY
@given(data=st.data())
def test_bidirectional_batch_sum_is_the_papers_total(data: st.DataObject) -> None:
    """Σ over a batch of one-direction episodes = ω_F · Σ_fwd P + ω_R · Σ_rev P (§III.C)."""
    B, T = data.draw(batch_dims())
    per_step = data.draw(st.booleans())
    p = data.draw(float_array((B, T) if per_step else (B,)))
    is_reverse = data.draw(bool_array((B,)))
    w_f, w_r = data.draw(weights), data.draw(weights)
    out = bidirectional_total(
        torch.as_tensor(p), torch.as_tensor(is_reverse), omega_f=w_f, omega_r=w_r
    ).numpy()
    for b in range(B):
        w = w_r if is_reverse[b] else w_f
        np.testing.assert_allclose(out[b], w * p[b], rtol=1e-12)
    p_ep = p if not per_step else p.sum(axis=1)
    literal = w_f * float(p_ep[~is_reverse].sum()) + w_r * float(p_ep[is_reverse].sum())
    assert out.sum() == pytest.approx(literal, rel=1e-9, abs=1e-9)


def test_smooth_off_reference_value_and_gradient_by_hand() -> None:
    """C · σ((‖a − a*‖_∞ − tol) / κ): on the box edge σ(0) = ½, and the gradient is
    C · σ'(0) / κ = 2 · ¼ / 0.05 = 10 on the farthest coordinate only."""
    a = torch.tensor([[[0.0, 0.1], [0.05, 0.0]]], dtype=torch.float64, requires_grad=True)
    out = smooth_unused_action_off_reference_continuous(
        a, torch.zeros(1, 2, 2, dtype=torch.float64), c_unused=2.0, tol=0.1, temperature=0.05
    )
    # Step 1: distance 0.05, σ(−1) · 2.
    expected = torch.tensor([[1.0, 2.0 / (1.0 + math.e)]], dtype=torch.float64)
    torch.testing.assert_close(out, expected)
    out[0, 0].backward()
    assert a.grad is not None
    torch.testing.assert_close(
        a.grad, torch.tensor([[[0.0, 10.0], [0.0, 0.0]]], dtype=torch.float64)
    )


def test_smooth_off_reference_tends_to_the_indicator() -> None:
    """σ((d − tol)/κ) → 1(d > tol) as κ → 0, away from the box edge; the indicator is numpy."""
    rng = np.random.default_rng(4)
    a = rng.uniform(-1, 1, (4, 8, 3))
    a_ref = a + rng.choice([-1, 1], a.shape) * rng.uniform(0, 0.3, a.shape)
    away = np.abs(np.abs(a - a_ref).max(axis=-1) - 0.1) > 0.01
    indicator = unused_action_off_reference_continuous(a, a_ref, c_unused=1.0, tol=0.1)
    smooth = smooth_unused_action_off_reference_continuous(
        torch.as_tensor(a), torch.as_tensor(a_ref), c_unused=1.0, tol=0.1, temperature=1e-4
    ).numpy()
    assert np.abs(smooth - indicator)[away].max() < 1e-12


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_learner_terms_keep_dtype_and_device(device: str, dtype: torch.dtype) -> None:
    """Results follow the first argument; a numpy argument is taken onto its device."""
    probs = torch.full((2, 3), 1 / 3, dtype=dtype, device=device)
    mask = np.array([[True, False, False], [False, False, True]])
    e = expected_unused_action_off_reference(probs, mask, c_unused=1.0)
    assert (e.dtype, e.device.type) == (dtype, device)
    p_d = direction_penalty(e, np.zeros(2), omega_dev=0.7, omega_unused=0.3)
    assert (p_d.dtype, p_d.device.type) == (dtype, device)
    total = bidirectional_total(p_d, np.array([False, True]), omega_f=1.0, omega_r=0.5)
    assert (total.dtype, total.device.type) == (dtype, device)
    a = torch.rand(2, 3, 2, dtype=dtype, device=device)
    s = smooth_unused_action_off_reference_continuous(
        a,
        np.zeros((2, 3, 2)),
        c_unused=1.0,
        tol=0.1,
        temperature=0.1,
    )
    assert (s.dtype, s.device.type) == (dtype, device)
    ints = torch.ones(2, 3, dtype=torch.long, device=device)
    e_int = expected_unused_action_off_reference(ints, mask, c_unused=1.0)
    assert e_int.dtype == torch.get_default_dtype()
    assert e_int.tolist() == [2.0, 2.0]


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------


def test_shape_mismatch_names_both_shapes() -> None:
    a, b = np.zeros((2, 3, 4)), np.zeros((2, 3, 5))
    with pytest.raises(ValueError, match=re.escape("states (2, 3, 4) and reference (2, 3, 5)")):
        deviation_per_step(a, b)
    with pytest.raises(ValueError, match=re.escape("(2, 3, 4) and reference_actions (2, 3, 5)")):
        unused_action_off_reference_continuous(a, b, c_unused=1.0, tol=0.1)
    with pytest.raises(ValueError, match=re.escape("rewards (2, 3) and per_step_penalty (2, 4)")):
        adjusted_rewards(a[..., 0], np.zeros((2, 4)), rho=1)
    ta, tb = torch.zeros(2, 3, 4), torch.zeros(2, 3, 5)
    with pytest.raises(ValueError, match=re.escape("(2, 3, 4) and reference_actions (2, 3, 5)")):
        smooth_unused_action_off_reference_continuous(
            ta, tb, c_unused=1.0, tol=0.1, temperature=0.1
        )
    with pytest.raises(ValueError, match=re.escape("p_dev (2,) and p_unused (3,)")):
        direction_penalty(torch.zeros(2), torch.zeros(3), omega_dev=1, omega_unused=1)
    with pytest.raises(ValueError, match=re.escape("action_probs (2, 3) and optimal_mask (2, 4)")):
        expected_unused_action_off_reference(
            torch.zeros(2, 3), torch.ones(2, 4, dtype=torch.bool), c_unused=1.0
        )


def test_bad_shapes_and_masks() -> None:
    s = np.zeros((2, 3, 1))
    with pytest.raises(ValueError, match=r"states must have shape \[B, T, F...\]"):
        deviation_per_step(s[..., 0], s[..., 0])
    with pytest.raises(ValueError, match=re.escape("mask must have shape [B, T] = (2, 3)")):
        deviation_per_step(s, s, mask=np.ones((3, 2), dtype=bool))
    with pytest.raises(ValueError, match="mask must be boolean"):
        deviation_per_step(s, s, mask=np.ones((2, 3)))
    with pytest.raises(ValueError, match="per_step must have shape"):
        episode_deviation(s)
    w = ONES
    with pytest.raises(ValueError, match=re.escape("is_reverse must have shape [B] = (2,)")):
        per_step_shares(s[..., 0], None, None, np.array([True]), np.array([3, 3]), **w)
    with pytest.raises(ValueError, match="is_reverse must be boolean"):
        per_step_shares(s[..., 0], None, None, np.array([0, 1]), np.array([3, 3]), **w)
    t = torch.zeros(2, 3)
    with pytest.raises(ValueError, match=re.escape("is_reverse must have shape [B] = (2,)")):
        bidirectional_total(t, torch.tensor([True]), omega_f=1, omega_r=1)
    with pytest.raises(ValueError, match="is_reverse must be boolean"):
        bidirectional_total(t[:, 0], torch.tensor([0, 1]), omega_f=1, omega_r=1)
    with pytest.raises(ValueError, match=r"p_direction must have shape \[B\] or \[B, T\]"):
        bidirectional_total(torch.zeros(2, 3, 1), torch.tensor([True, False]), omega_f=1, omega_r=1)
    with pytest.raises(ValueError, match="optimal_mask must be boolean"):
        expected_unused_action_off_reference(t, torch.ones(2, 3), c_unused=1.0)
    with pytest.raises(ValueError, match="temperature must be > 0"):
        smooth_unused_action_off_reference_continuous(
            torch.zeros(1, 1, 1), torch.zeros(1, 1, 1), c_unused=1.0, tol=0.1, temperature=0.0
        )
    with pytest.raises(ValueError, match="torch tensor or a numpy array, got list"):
        direction_penalty([0.0], torch.zeros(1), omega_dev=1, omega_unused=1)  # type: ignore[arg-type]


def test_unknown_names_list_valid_ones() -> None:
    s = np.zeros((1, 2, 2))
    with pytest.raises(ValueError, match="unknown norm 'l1'; valid: 'squared', 'l2'"):
        deviation_per_step(s, s, norm="l1")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown reduce 'max'; valid: 'sum', 'mean'"):
        episode_deviation(s[..., 0], reduce="max")  # type: ignore[arg-type]


def test_discrete_action_errors() -> None:
    with pytest.raises(ValueError, match=r"only defined for discrete action sets.*off_reference"):
        unused_action_coverage(np.zeros((1, 3)), 4, c_unused=1.0)
    with pytest.raises(ValueError, match="must be integer action ids"):
        unused_action_coverage(np.zeros((1, 3), dtype=bool), 4, c_unused=1.0)
    with pytest.raises(
        ValueError, match=re.escape("in [0, 3] (num_actions=4), got 4 at episode 1")
    ):
        unused_action_coverage(np.array([[0, 1], [2, 4]]), 4, c_unused=1.0)
    with pytest.raises(ValueError, match="got -1 at episode 0, step 1"):
        unused_action_coverage(np.array([[0, -1]]), 4, c_unused=1.0)
    with pytest.raises(ValueError, match="num_actions must be an integer >= 1, got 0"):
        unused_action_coverage(np.array([[0]]), 0, c_unused=1.0)
    actions = np.array([[0, 3]])
    optimal = np.ones((1, 2, 3), dtype=bool)
    with pytest.raises(ValueError, match=re.escape("in [0, 2] (num_actions=3), got 3")):
        unused_action_off_reference_discrete(actions, optimal, c_unused=1.0)
    with pytest.raises(ValueError, match=re.escape("optimal_mask (1, 3, 3) and actions (1, 2)")):
        unused_action_off_reference_discrete(actions, np.ones((1, 3, 3), dtype=bool), c_unused=1.0)
    with pytest.raises(ValueError, match="optimal_mask must be boolean"):
        unused_action_off_reference_discrete(actions, np.ones((1, 2, 4)), c_unused=1.0)
    with pytest.raises(ValueError, match="only defined for discrete action sets"):
        unused_action_off_reference_discrete(np.zeros((1, 2)), optimal, c_unused=1.0)


def test_lost_coverage_and_bad_lengths_raise() -> None:
    d = np.zeros((2, 3))
    rev = np.array([False, False])
    w = ONES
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
    (
        "c_unused",
        lambda v: expected_unused_action_off_reference(
            torch.zeros(1, 2), torch.ones(1, 2, dtype=torch.bool), c_unused=v
        ),
    ),
    (
        "omega_dev",
        lambda v: direction_penalty(torch.zeros(1), torch.zeros(1), omega_dev=v, omega_unused=1),
    ),
    (
        "omega_unused",
        lambda v: direction_penalty(torch.zeros(1), torch.zeros(1), omega_dev=1, omega_unused=v),
    ),
    (
        "omega_f",
        lambda v: bidirectional_total(torch.zeros(1), torch.tensor([False]), omega_f=v, omega_r=1),
    ),
    (
        "tol",
        lambda v: smooth_unused_action_off_reference_continuous(
            torch.zeros(1, 1, 1), torch.zeros(1, 1, 1), c_unused=1.0, tol=v, temperature=0.1
        ),
    ),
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


@dataclass(frozen=True)
class Weights:
    """The four weights :func:`penalties.step_penalty` reads (a PenaltySpec in the product)."""

    omega_dev: float
    omega_unused: float
    omega_f: float
    omega_r: float


@PROPERTY
@given(
    state=st.lists(QUARTERS, min_size=3, max_size=3),
    reference=st.lists(QUARTERS, min_size=3, max_size=3),
    norm=st.sampled_from(NORMS),
    threshold=st.one_of(st.none(), st.sampled_from([0.0, 0.5, 1.0, 2.0])),
)
def test_step_deviation_equals_batched(
    state: list[float], reference: list[float], norm: penalties.Norm, threshold: float | None
) -> None:
    s, r = np.array(state), np.array(reference)
    batched = deviation_per_step(s[None, None], r[None, None], norm=norm, threshold=threshold)
    step = penalties.step_deviation(s, r, norm=norm, threshold=threshold)
    assert step == pytest.approx(float(batched[0, 0]))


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
    step_weights = Weights(omega_dev=w_dev, omega_unused=w_unused, omega_f=w_f, omega_r=w_r)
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
