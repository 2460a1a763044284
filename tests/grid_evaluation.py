"""What the protocol's evaluation on the grid maze determines, whatever the policy learnt.

Used where a test's training budget is too small to fix the success rate itself: instead of the
always-true ``0 <= success_rate <= 1``, the evaluation's numbers must agree with each other and
with the env (docs/method.md "Evaluation protocol"):

* the evaluation env is unshaped and pays 1.0 exactly on reaching the goal, so the mean return
  *equals* the success rate;
* the success rate is a count over ``evaluation.episodes``;
* a failed episode runs to the time limit; a successful one takes at least
  ``env.min_start_distance`` steps (its random start's BFS distance from the goal) and at most
  the limit, which bounds the mean episode length from both sides.

(`tests/` is on sys.path because pytest inserts the directory of `tests/conftest.py`.)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from bidirpen_ray import metrics
from bidirpen_ray.runtime.bridge import env_config_for
from bidirpen_ray.runtime.env_factory import make_training_env


def evaluation_time_limit(exp: Any) -> int:
    """The time limit of ``exp``'s evaluation env (``4 · (H + W)`` by default)."""
    env = make_training_env(env_config_for(exp, evaluation=True))
    try:
        return int(env.unwrapped.max_episode_steps)
    finally:
        env.close()


def check_grid_evaluation(
    episodes: int,
    success_rate: float,
    return_mean: float,
    episode_length_mean: float,
    *,
    limit: int,
    min_start_distance: int,
) -> None:
    """Assert the three invariants above for one evaluation's numbers."""
    numbers = (episodes, success_rate, return_mean, episode_length_mean)
    successes = success_rate * episodes
    assert math.isclose(successes, round(successes), abs_tol=1e-9), numbers
    assert return_mean == success_rate, numbers
    k = round(successes)
    steps = episode_length_mean * episodes
    fewest = (episodes - k) * limit + k * min_start_distance
    assert fewest - 1e-6 <= steps <= episodes * limit + 1e-6, (numbers, limit)


def assert_grid_evaluation(evaluation: Any, exp: Any) -> None:
    """The invariants for ``evaluation`` (an ``EvaluationResult``) of the experiment ``exp``."""
    assert exp.env.random_start, "the length bounds assume the grid's random forward starts"
    assert evaluation.episodes == exp.evaluation.episodes
    check_grid_evaluation(
        evaluation.episodes,
        evaluation.success_rate,
        evaluation.return_mean,
        evaluation.episode_length_mean,
        limit=evaluation_time_limit(exp),
        min_start_distance=exp.env.min_start_distance,
    )


def assert_grid_evaluation_metrics(
    values: Mapping[str, Any], *, episodes: int, limit: int = 40, min_start_distance: int = 4
) -> None:
    """The invariants for logged ``evaluation/...`` metrics (MLflow, Tune results).

    Defaults: GridMaze-5x5-v0's time limit 4 · (5 + 5) and the schema's ``min_start_distance``.
    """
    assert values[metrics.EVAL_EPISODES] == episodes
    check_grid_evaluation(
        episodes,
        values[metrics.EVAL_SUCCESS_RATE],
        values[metrics.EVAL_RETURN_MEAN],
        values[metrics.EVAL_EPISODE_LENGTH_MEAN],
        limit=limit,
        min_start_distance=min_start_distance,
    )
