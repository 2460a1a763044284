"""Reference trajectories: forward per seed or nearest start, reverse suffixes (§III.B–C)."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bidirpen_ray import reference
from bidirpen_ray.envs.grid_maze import GridMazeEnv
from bidirpen_ray.reference import (
    ReferenceSet,
    ReferenceTrajectory,
    grid_reference,
    nearest_in_window,
    time_aligned,
)


def _line(n: int, offset: float = 0.0) -> np.ndarray:
    """States 0, 1, …, n on one feature, shifted by ``offset``."""
    return (np.arange(n + 1, dtype=np.float64) + offset)[:, None]


def test_doctests() -> None:
    assert doctest.testmod(reference).failed == 0


def test_time_aligned_clips_at_the_final_state() -> None:
    ref = _line(3)
    out = time_aligned(ref, np.array([[0, 2], [3, 9]]))
    assert out.shape == (2, 2, 1)
    assert out[..., 0].tolist() == [[0.0, 2.0], [3.0, 3.0]]
    with pytest.raises(ValueError, match=">= 0"):
        time_aligned(ref, [-1])


@given(
    n=st.integers(1, 30),
    t=st.integers(0, 40),
    w=st.integers(0, 5),
    x=st.floats(-10, 40, allow_nan=False),
)
def test_nearest_in_window_is_the_argmin_over_the_window(n: int, t: int, w: int, x: float) -> None:
    ref = _line(n) * 0.5
    got = nearest_in_window(ref, [[x]], [t], w)[0, 0]
    centre = min(t, n)
    window = ref[max(centre - w, 0) : min(centre + w, n) + 1, 0]
    assert got == window[np.argmin(np.abs(window - x))]


def test_window_zero_is_time_aligned() -> None:
    ref = np.random.default_rng(0).normal(size=(7, 3))
    t = np.array([0, 3, 6, 10])
    np.testing.assert_array_equal(
        nearest_in_window(ref, np.zeros((4, 3)), t, 0), time_aligned(ref, t)
    )


def test_suffix_is_the_reverse_reference() -> None:
    actions = np.arange(5, dtype=np.float64)[:, None]
    demo = ReferenceTrajectory(_line(5), actions, seed=7, demo_id=2)
    tail = demo.suffix(3)
    assert tail.length == 2
    assert tail.states[:, 0].tolist() == [3.0, 4.0, 5.0]
    assert tail.actions is not None
    assert tail.actions[:, 0].tolist() == [3.0, 4.0]
    assert (tail.seed, tail.demo_id, tail.start_index) == (7, 2, 3)
    assert demo.suffix(5).length == 0
    with pytest.raises(ValueError, match=r"\[0, T\* = 5\]"):
        demo.suffix(6)


def test_aligned_actions_repeat_the_last_action() -> None:
    demo = ReferenceTrajectory(_line(3), np.array([[1.0], [2.0], [3.0]]))
    assert demo.aligned_actions([0, 2, 3, 10])[:, 0].tolist() == [1.0, 3.0, 3.0, 3.0]
    with pytest.raises(ValueError, match="no actions"):
        ReferenceTrajectory(_line(3)).aligned_actions(0)


def test_shapes_are_checked() -> None:
    with pytest.raises(ValueError, match=r"\[T\* \+ 1, F\]"):
        ReferenceTrajectory(np.zeros(4))
    with pytest.raises(ValueError, match="T\\* = 3 rows"):
        ReferenceTrajectory(_line(3), np.zeros((2, 1)))


def test_forward_reference_by_seed_then_by_nearest_start() -> None:
    refs = ReferenceSet.from_features([_line(4), _line(6, 10.0), _line(5, 20.0)], seeds=[3, 8, 11])
    assert refs.demo_lengths == (4, 6, 5)
    # Exact seed wins even when another demo starts nearer.
    assert refs.forward(8, [19.0]).demo_id == 1
    # Unknown seed: nearest φ(s_0).
    assert refs.forward(999, [18.0]).demo_id == 2
    assert refs.forward(None, [1.0]).demo_id == 0
    with pytest.raises(ValueError, match="1 features"):
        ReferenceSet.from_features([np.zeros((3, 2))], seeds=[0]).forward(None, [0.0])


def test_reverse_reference_of_a_set() -> None:
    refs = ReferenceSet.from_features([_line(4), _line(6, 10.0)], seeds=[0, 1])
    tail = refs.reverse(1, 4)
    assert tail.states[:, 0].tolist() == [14.0, 15.0, 16.0]
    assert (tail.demo_id, tail.start_index) == (1, 4)
    with pytest.raises(ValueError, match="demo_id"):
        refs.reverse(2, 0)


def test_set_rejects_mixed_feature_dims() -> None:
    with pytest.raises(ValueError, match="different feature dims"):
        ReferenceSet([ReferenceTrajectory(np.zeros((2, 1))), ReferenceTrajectory(np.zeros((2, 2)))])


@pytest.mark.parametrize("reverse", [False, True])
def test_grid_maze_bfs_reference_behind_the_same_interface(reverse: bool) -> None:
    env = GridMazeEnv(layout="maze8", reverse_probability=1.0 if reverse else 0.0)
    _, info = env.reset(seed=3)
    ref = grid_reference(env)
    assert ref.states.tolist() == [list(c) for c in info["reference"]]
    assert ref.actions is not None
    assert len(ref.actions) == ref.length
    # Following the reference actions walks the reference states.
    for t, action in enumerate(ref.actions):
        _, _, terminated, _, info = env.step(int(action))
        np.testing.assert_array_equal(info["position"], ref.aligned_states(t + 1))
    assert terminated
