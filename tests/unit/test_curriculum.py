"""Unit tests for the Ray-free curricula: RFCL reverse (t_i, δ, m) and PLR forward (β, ρ).

Sampling-frequency checks draw N starts and allow 5 binomial standard deviations,
|f_k − w_k| ≤ 5 √(w_k (1 − w_k) / N), so a correct sampler fails with probability < 1e-5.
"""

from __future__ import annotations

import doctest
import json
import math

import numpy as np
import pytest

from bidirpen_ray.curriculum import ForwardCurriculum, ReverseCurriculum, forward
from bidirpen_ray.specs import ForwardCurriculumSpec, ReverseCurriculumSpec

DEFAULT_START_WEIGHTS = ReverseCurriculumSpec().start_weights

N_DRAWS = 10_000


def _reverse(
    demo_lengths: list[int], *, rng_seed: int | None = None, **settings: object
) -> ReverseCurriculum:
    """A reverse curriculum over ``demo_lengths`` with these settings (the rest at defaults)."""
    return ReverseCurriculum(
        demo_lengths, ReverseCurriculumSpec.model_validate(settings), rng_seed=rng_seed
    )


def _forward(
    seeds: list[int], *, rng_seed: int | None = None, **settings: object
) -> ForwardCurriculum:
    """A forward curriculum over ``seeds`` with these settings (the rest at defaults)."""
    return ForwardCurriculum(
        seeds, ForwardCurriculumSpec.model_validate(settings), rng_seed=rng_seed
    )


def _binomial_tolerance(p: float, n: int = N_DRAWS) -> float:
    return 5.0 * math.sqrt(p * (1.0 - p) / n)


def _advance(cur: ReverseCurriculum, demo_id: int, times: int) -> None:
    """Succeed at the frontier until t_i has moved ``times`` times (m successes each)."""
    for _ in range(times):
        moved = False
        while not moved:
            moved = cur.record(demo_id, cur.start_pointers[demo_id], True).moved


# --------------------------------------------------------------------------- reverse ----
def test_pointer_starts_at_final_state_index() -> None:
    cur = _reverse([7, 3])
    assert cur.start_pointers == (7, 3)
    assert cur.progress()["reverse/mean_relative_pointer"] == 1.0


def test_pointer_moves_back_by_delta_after_m_successes_and_not_below_zero() -> None:
    cur = _reverse([5], step_size=2, success_streak=3)
    for _ in range(2):
        assert not cur.record(0, 5, True).moved
    update = cur.record(0, 5, True)
    assert update.counted
    assert update.moved
    assert update.start_pointer == 3
    _advance(cur, 0, 1)
    assert cur.start_pointers == (1,)
    _advance(cur, 0, 1)
    assert cur.start_pointers == (0,)  # max(1 − δ, 0)
    # At 0 the pointer stays; m successes there solve the demo.
    for _ in range(2):
        assert not cur.record(0, 0, True).solved
    update = cur.record(0, 0, True)
    assert update.solved
    assert not update.moved
    assert cur.start_pointers == (0,)


def test_failure_resets_streak() -> None:
    cur = _reverse([10], success_streak=3)
    for outcome in (True, True, False, True, True):
        assert not cur.record(0, 10, outcome).moved
    assert cur.start_pointers == (10,)
    assert cur.record(0, 10, True).moved
    assert cur.start_pointers == (9,)


def test_episodes_not_at_frontier_do_not_count() -> None:
    cur = _reverse([10], success_streak=2)
    _advance(cur, 0, 3)  # t_i = 7
    for start in (8, 9, 10, 0, 3):
        update = cur.record(0, start, True)
        assert not update.counted
        assert not update.moved
    assert cur.start_pointers == (7,)
    # An off-frontier failure does not break a frontier streak either.
    cur.record(0, 7, True)
    cur.record(0, 8, False)
    assert cur.record(0, 7, True).moved


def test_start_sampling_follows_weights() -> None:
    cur = _reverse([100], step_size=10, success_streak=1)
    _advance(cur, 0, 5)  # t_i = 50, far from T_i: no clipping
    rng = np.random.default_rng(0)
    offsets = np.array([cur.sample_start(rng).offset for _ in range(N_DRAWS)])
    for k, w in enumerate(DEFAULT_START_WEIGHTS):
        freq = float(np.mean(offsets == k))
        assert abs(freq - w) <= _binomial_tolerance(w), (k, freq, w)
    assert set(np.unique(offsets)) <= set(range(len(DEFAULT_START_WEIGHTS)))


def test_start_sampling_clipped_at_final_state() -> None:
    cur = _reverse([20], success_streak=1)
    _advance(cur, 0, 2)  # t_i = 18, T_i = 20: k ≥ 2 clips to 20
    rng = np.random.default_rng(1)
    starts = np.array([cur.sample_start(rng).start_index for _ in range(N_DRAWS)])
    assert starts.min() == 18
    assert starts.max() == 20
    expected = {18: 0.5, 19: 0.25, 20: 0.25}
    for start, w in expected.items():
        assert abs(float(np.mean(starts == start)) - w) <= _binomial_tolerance(w)
    # At the initial pointer every start is the final state.
    fresh = _reverse([20])
    assert {fresh.sample_start(rng).start_index for _ in range(50)} == {20}


@pytest.mark.parametrize(("start", "expected"), [(30, 16), (29, 16), (27, 17), (15, 21), (0, 26)])
def test_time_limit_formula(start: int, expected: int) -> None:
    cur = _reverse([30])
    assert cur.time_limit(0, start) == expected == 16 + (30 - start) // 3


def test_sampled_time_limit_matches_formula() -> None:
    cur = _reverse([40, 12], base_time_limit=5, time_limit_divisor=4, rng_seed=3)
    for _ in range(200):
        choice = cur.sample_start()
        T_i = cur.demo_lengths[choice.demo_id]
        assert choice.time_limit == 5 + (T_i - choice.start_index) // 4


def _solve(cur: ReverseCurriculum, demo_id: int) -> None:
    while not cur.record(demo_id, cur.start_pointers[demo_id], True).solved:
        pass


def test_stage_done_flips_exactly_above_solved_fraction() -> None:
    cur = _reverse([1] * 20, success_streak=2)
    for i in range(18):
        _solve(cur, i)
        assert not cur.stage_done
    assert cur.solved_share == pytest.approx(0.9)
    assert not cur.stage_done  # 90 % is not > 90 %
    _solve(cur, 18)
    assert cur.stage_done
    assert cur.progress()["reverse/stage_done"] is True


def test_solved_fraction_one_means_all_solved() -> None:
    cur = _reverse([1, 1], success_streak=1, solved_fraction=1.0)
    _solve(cur, 0)
    assert not cur.stage_done
    _solve(cur, 1)
    assert cur.stage_done


def test_sampling_skips_solved_demos_until_all_solved() -> None:
    cur = _reverse([1, 1, 1], success_streak=1, rng_seed=0)
    _solve(cur, 0)
    _solve(cur, 2)
    assert {cur.sample_start().demo_id for _ in range(100)} == {1}
    _solve(cur, 1)
    assert {cur.sample_start().demo_id for _ in range(200)} == {0, 1, 2}


def test_reverse_state_dict_round_trip_reproduces_samples() -> None:
    cur = _reverse([30, 12, 8], success_streak=2, rng_seed=7)
    for _ in range(40):
        choice = cur.sample_start()
        cur.record(choice.demo_id, choice.start_index, choice.offset % 2 == 0)
    state = json.loads(json.dumps(cur.state_dict()))
    restored = _reverse([30, 12, 8], success_streak=2, rng_seed=123)
    restored.load_state_dict(state)
    assert restored.start_pointers == cur.start_pointers
    assert restored.progress() == cur.progress()
    # Internal rng and an external rng with the same state give the same future.
    assert [cur.sample_start() for _ in range(50)] == [restored.sample_start() for _ in range(50)]
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    assert [cur.sample_start(a) for _ in range(50)] == [restored.sample_start(b) for _ in range(50)]
    for _ in range(6):
        assert cur.record(0, cur.start_pointers[0], True) == restored.record(
            0, restored.start_pointers[0], True
        )


def test_reverse_load_state_dict_rejects_other_demos() -> None:
    state = _reverse([5, 6]).state_dict()
    with pytest.raises(ValueError, match="demo_lengths"):
        _reverse([5, 7]).load_state_dict(state)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"demo_lengths": []}, "demo_lengths"),
        ({"demo_lengths": [3, 0]}, "demo_lengths"),
        ({"step_size": 0}, "step_size\n  Input should be greater than 0"),
        ({"success_streak": 0}, "success_streak\n  Input should be greater than 0"),
        ({"start_weights": [0.5, 0.4]}, "start_weights must be non-empty and sum to 1"),
        ({"start_weights": [1.5, -0.5]}, "start_weights.1\n  Input should be greater than or"),
        ({"start_weights": [float("inf"), 0.0]}, "start_weights.0\n  Input should be a finite"),
        ({"start_weights": []}, "start_weights must be non-empty"),
        ({"solved_fraction": 0.0}, "solved_fraction\n  Input should be greater than 0"),
        ({"solved_fraction": 1.1}, "solved_fraction\n  Input should be less than or equal to 1"),
        ({"base_time_limit": 0}, "base_time_limit"),
        ({"time_limit_divisor": 0}, "time_limit_divisor"),
    ],
)
def test_reverse_bad_arguments(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"demo_lengths": [4]}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        _reverse(**args)  # type: ignore[arg-type]


def test_reverse_record_rejects_out_of_range() -> None:
    cur = _reverse([4])
    with pytest.raises(ValueError, match="demo_id"):
        cur.record(1, 0, True)
    with pytest.raises(ValueError, match=r"start_index must be in \[0, T_i = 4\]"):
        cur.record(0, 5, True)


# --------------------------------------------------------------------------- forward ----
def test_forward_doctests() -> None:
    assert doctest.testmod(forward, raise_on_error=True).failed == 0


def test_unseen_seeds_are_visited_once_before_replay() -> None:
    seeds = [11, 22, 33, 44, 55]
    cur = _forward(seeds, rng_seed=0)
    np.testing.assert_allclose(cur.probabilities(), np.full(5, 0.2))
    visited = []
    for _ in range(5):
        seed = cur.sample_seed()
        visited.append(seed)
        cur.record(seed, 0.0, False)
    assert sorted(visited) == seeds
    assert cur.progress()["forward/seen_fraction"] == 1.0


def test_mixed_outcomes_score_highest() -> None:
    cur = _forward([1, 2, 3], staleness_coef=0.0)
    for outcome in (True, False, True, False, True):
        cur.record(1, 1.0 * outcome, outcome)
    for _ in range(5):
        cur.record(2, 1.0, True)  # always solved
        cur.record(3, 0.0, False)  # never solved
    np.testing.assert_allclose(cur.scores(), [0.6 * 0.4, 0.0, 0.0])
    p = cur.probabilities()
    assert p[0] > p[1]
    assert p[0] > p[2]
    assert p[1] == pytest.approx(p[2])


def test_score_uses_only_last_window() -> None:
    cur = _forward([1], score_window=3)
    for outcome in (True, False, False, False):
        cur.record(1, 0.0, outcome)
    assert cur.scores()[0] == 0.0  # the early success has left the window


def test_rank_transform_hand_computed() -> None:
    # Records 10: T, F (p = .5, S = .25); 20: T (S = 0); 30: F (S = 0); c = 4, C = (2, 3, 4).
    # Ranks (1, 2, 2), β = .5: h^2 = (1, 1/4, 1/4) → P_S = (2/3, 1/6, 1/6).
    # Staleness (2, 1, 0) → P_C = (2/3, 1/3, 0); ρ = .1: P = .9 P_S + .1 P_C.
    cur = _forward([10, 20, 30], temperature=0.5, staleness_coef=0.1)
    cur.record(10, 1.0, True)
    cur.record(10, 0.0, False)
    cur.record(20, 1.0, True)
    cur.record(30, 0.0, False)
    expected = [0.9 * 2 / 3 + 0.1 * 2 / 3, 0.9 / 6 + 0.1 / 3, 0.9 / 6]
    np.testing.assert_allclose(cur.probabilities(), expected)
    assert cur.probabilities().sum() == pytest.approx(1.0)


def test_default_temperature_sharpens_ranks() -> None:
    # Scores (.25, .16, 0) → ranks (1, 2, 3); β = .1: h^10 = (1, 2^-10, 3^-10).
    cur = _forward([1, 2, 3], staleness_coef=0.0)
    for outcome in (True, False):
        cur.record(1, 0.0, outcome)
    for outcome in (True, False, False, False, False):
        cur.record(2, 0.0, outcome)
    cur.record(3, 0.0, False)
    h = np.array([1.0, 2.0**-10, 3.0**-10])
    np.testing.assert_allclose(cur.probabilities(), h / h.sum())


def test_staleness_raises_long_unsampled_seed() -> None:
    cur = _forward([1, 2], staleness_coef=0.5)
    cur.record(1, 0.0, False)
    cur.record(2, 0.0, False)  # equal scores, seed 1 staler by one episode
    before = cur.probabilities()[1]
    for _ in range(10):
        cur.record(2, 0.0, False)
    after = cur.probabilities()
    assert after[0] > before  # seed 1 unplayed for 11 episodes
    # P_S is uniform (tie), P_C is all on seed 1: P = .5 · .5 + .5 · 1.
    np.testing.assert_allclose(after, [0.75, 0.25])


def test_forward_state_dict_round_trip_reproduces_samples() -> None:
    seeds = list(range(100, 108))
    cur = _forward(seeds, rng_seed=4)
    for i in range(30):
        seed = cur.sample_seed()
        cur.record(seed, float(i), (seed + i) % 3 == 0)
    state = json.loads(json.dumps(cur.state_dict()))
    restored = _forward(seeds, rng_seed=99)
    restored.load_state_dict(state)
    np.testing.assert_array_equal(restored.probabilities(), cur.probabilities())
    assert [cur.sample_seed() for _ in range(40)] == [restored.sample_seed() for _ in range(40)]
    a, b = np.random.default_rng(8), np.random.default_rng(8)
    assert [cur.sample_seed(a) for _ in range(40)] == [restored.sample_seed(b) for _ in range(40)]
    assert restored.progress() == cur.progress()


def test_forward_load_state_dict_rejects_other_seeds() -> None:
    with pytest.raises(ValueError, match="seeds"):
        _forward([1, 2]).load_state_dict(_forward([1, 3]).state_dict())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"seeds": []}, "seeds must hold at least one seed"),
        ({"seeds": [1, 1]}, "seeds must be distinct"),
        ({"temperature": 0.0}, "temperature\n  Input should be greater than 0"),
        ({"temperature": -1.0}, "temperature\n  Input should be greater than 0"),
        ({"temperature": float("inf")}, "temperature\n  Input should be a finite number"),
        ({"staleness_coef": 1.5}, "staleness_coef\n  Input should be less than or equal to 1"),
        ({"staleness_coef": -0.1}, "staleness_coef\n  Input should be greater than or equal"),
        ({"score_window": 0}, "score_window\n  Input should be greater than 0"),
    ],
)
def test_forward_bad_arguments(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"seeds": [1, 2]}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        _forward(**args)  # type: ignore[arg-type]


def test_forward_record_rejects_unknown_seed() -> None:
    with pytest.raises(ValueError, match="seed must be one of"):
        _forward([1, 2]).record(3, 0.0, True)
