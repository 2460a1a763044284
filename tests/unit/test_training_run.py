"""The one run loop (`training.TrainingRun`) on a stand-in algorithm: no Ray, seconds.

What `bidirpen train` and every Tune trial rely on: demos are prepared once, before the algorithm
is built; the loop stops at `exp.stop` and flags only the last report; a restored run continues
its iteration count; Ray's log level is left as the application set it.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import pytest

from bidirpen_ray import metrics, training
from bidirpen_ray.config import load_config


class FakeAlgorithm:
    """What TrainingRun uses of an RLlib Algorithm: train, save/restore, stop, get_module and
    the callbacks (none here: no curriculum)."""

    def __init__(self, steps_per_iteration: int) -> None:
        self.callbacks: list[Any] = []
        self.steps_per_iteration = steps_per_iteration
        self.sampled = 0
        self.stopped = False
        self.restored_from: str | None = None

    def train(self) -> dict[str, Any]:
        self.sampled += self.steps_per_iteration
        return {
            metrics.ENV_RUNNERS: {
                metrics.RLLIB_ENV_STEPS_LIFETIME: self.sampled,
                metrics.RLLIB_EPISODE_RETURN_MEAN: 0.5,
                metrics.SUCCESS_RATE: 0.25,
            },
            metrics.LEARNERS: {"default_policy": {"total_loss": 1.5}},
        }

    def save_to_path(self, path: str) -> None:
        Path(path).mkdir(parents=True)
        (Path(path) / "sampled").write_text(str(self.sampled))

    def restore_from_path(self, path: str) -> None:
        self.restored_from = path
        self.sampled = int((Path(path) / "sampled").read_text())

    def stop(self) -> None:
        self.stopped = True

    def get_module(self) -> None:
        return None


class FakeConfig:
    def __init__(self, algo: FakeAlgorithm) -> None:
        self.algo = algo

    def build_algo(self) -> FakeAlgorithm:
        return self.algo


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The order of demo preparations and algorithm builds; each build gets a new algorithm."""
    order: list[str] = []

    def prepare_demos(exp: Any) -> None:
        order.append("prepare_demos")

    def build_algorithm_config(exp: Any) -> FakeConfig:
        order.append("build")
        return FakeConfig(FakeAlgorithm(steps_per_iteration=100))

    monkeypatch.setattr(training, "prepare_demos", prepare_demos)
    monkeypatch.setattr(training, "build_algorithm_config", build_algorithm_config)
    return order


def _exp(*overrides: str) -> Any:
    return load_config(None, ["env.name=GridMaze-5x5-v0", "stop.env_steps=250", *overrides])


def test_demos_are_prepared_once_and_before_the_build(calls: list[str]) -> None:
    run = training.TrainingRun(_exp())
    run.prepare()
    run.prepare()
    with run:
        pass
    assert calls == ["prepare_demos", "build"]


def test_build_prepares_the_demos_when_nobody_did(calls: list[str]) -> None:
    with training.TrainingRun(_exp()):
        pass
    assert calls == ["prepare_demos", "build"]


def test_loop_stops_at_the_env_step_budget_and_flags_only_the_last_report(
    calls: list[str],
) -> None:
    with training.TrainingRun(_exp()) as run:
        reports = list(run.iterations())
        algo = run.algorithm
    assert [r.env_steps for r in reports] == [100, 200, 300]
    assert [r.iteration for r in reports] == [1, 2, 3]
    assert [r.last for r in reports] == [False, False, True]
    assert reports[0].metrics[metrics.learner_key("total_loss", "default_policy")] == 1.5
    assert algo.stopped


def test_loop_stops_at_the_iteration_limit(calls: list[str]) -> None:
    with training.TrainingRun(_exp("stop.iterations=2", "stop.env_steps=100000")) as run:
        reports = list(run.iterations())
    assert [r.iteration for r in reports] == [1, 2]
    assert reports[-1].last


def test_restored_run_continues_the_iteration_count(calls: list[str], tmp_path: Path) -> None:
    with training.TrainingRun(_exp()) as first:
        iterator = first.iterations()
        next(iterator)
        next(iterator)
        first.save(tmp_path)
    state = json.loads((tmp_path / training.STATE_FILE).read_text())
    assert state["iteration"] == 2
    assert state["train_seconds"] == pytest.approx(first.train_seconds)
    assert state["next_evaluation"] == 0  # no evaluation during training configured
    assert state[training.CURRICULUM_STATE] is None  # a run without a curriculum
    with training.TrainingRun(_exp()) as second:
        second.restore(tmp_path)
        reports = list(second.iterations())
        assert second.algorithm.restored_from == str(tmp_path / training.ALGORITHM_DIR)
    assert [(r.iteration, r.env_steps, r.last) for r in reports] == [(3, 300, True)]


def test_evaluate_needs_a_module(calls: list[str]) -> None:
    with (
        training.TrainingRun(_exp()) as run,
        pytest.raises(RuntimeError, match="no default RLModule"),
    ):
        run.evaluate()


def test_a_run_is_built_once(calls: list[str]) -> None:
    run = training.TrainingRun(_exp())
    with run, pytest.raises(RuntimeError, match="built already"):
        run.build()
    assert calls == ["prepare_demos", "build"]


def test_ensure_ray_keeps_the_level_the_application_gave_ray(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    seen: dict[str, Any] = {}
    monkeypatch.setattr(training.ray, "is_initialized", lambda: False)
    monkeypatch.setattr(training.ray, "init", lambda **kwargs: seen.update(kwargs))
    ray_logger = logging.getLogger("ray")
    rllib_logger = logging.getLogger("ray.rllib")
    old_levels = ray_logger.level, rllib_logger.level
    try:
        ray_logger.setLevel(logging.ERROR)
        rllib_logger.setLevel(logging.NOTSET)
        training.ensure_ray()
        assert seen["logging_level"] == logging.ERROR
        assert rllib_logger.level == logging.NOTSET  # library code sets no level of its own
        ray_logger.setLevel(logging.DEBUG)
        training.ensure_ray()
        assert seen["logging_level"] == logging.DEBUG
    finally:
        ray_logger.setLevel(old_levels[0])
        rllib_logger.setLevel(old_levels[1])


def test_evaluations_during_training_come_at_each_interval(
    calls: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    evaluated: list[int | None] = []

    def evaluate_module(module: Any, exp: Any, episodes: int | None = None) -> Any:
        evaluated.append(episodes)
        return training.EvaluationResult(episodes or 0, 0.5, 0.25, 10.0)

    monkeypatch.setattr(training, "evaluate_module", evaluate_module)
    monkeypatch.setattr(FakeAlgorithm, "get_module", lambda self: object())
    exp = _exp(
        "stop.env_steps=700", "evaluation.interval_env_steps=250", "evaluation.interval_episodes=7"
    )
    with training.TrainingRun(exp) as run:
        reports = list(run.iterations())
    # 100 steps per iteration: 250 is crossed at 300 and 500 at 500; 750 is never reached.
    with_eval = [r.env_steps for r in reports if metrics.PERIODIC_EVAL_SUCCESS_RATE in r.metrics]
    assert with_eval == [300, 500]
    assert evaluated == [7, 7]
    last = next(r for r in reports if r.env_steps == 500).metrics
    assert last[metrics.PERIODIC_EVAL_EPISODES] == 7
    assert last[metrics.PERIODIC_EVAL_RETURN_MEAN] == 0.25
    assert 0 <= last[metrics.PERIODIC_EVAL_TRAIN_SECONDS] <= run.train_seconds


def test_plain_dp_curves_run_over_iterations_and_every_other_run_over_env_steps() -> None:
    report = training.IterationReport(
        iteration=3, env_steps=0, episode_return_mean=0.0, success_rate=0.0, seconds=1.0
    )
    plain_dp = load_config(
        None,
        [
            "env.name=PushCube-v1",
            "algorithm.name=dp",
            "algorithm.dp.self_imitation=false",
            "stop.iterations=5",
        ],
    )
    self_imitating_dp = load_config(None, ["env.name=PushCube-v1", "algorithm.name=dp"])
    assert not plain_dp.samples_env_steps
    assert training.progress_step(plain_dp, report) == 3
    sampled = training.IterationReport(
        iteration=3, env_steps=900, episode_return_mean=0.0, success_rate=0.0, seconds=1.0
    )
    for exp in (self_imitating_dp, _exp()):
        assert exp.samples_env_steps
        assert training.progress_step(exp, sampled) == 900
