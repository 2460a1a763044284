"""`train()` end to end on local Ray (2 CPUs): every Table I configuration, metrics, evaluation."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from grid_evaluation import assert_grid_evaluation, assert_grid_evaluation_metrics
from mlflow.tracking import MlflowClient

from bidirpen_ray import metrics
from bidirpen_ray.config import VARIANTS, load_config
from bidirpen_ray.training import train

TINY = [
    "env.name=GridMaze-5x5-v0",
    "env.num_envs_per_env_runner=2",
    "algorithm.train_batch_size=256",
    "algorithm.minibatch_size=64",
    "algorithm.num_epochs=2",
    "stop.env_steps=500",
    "evaluation.episodes=10",
    "tracking.enabled=false",
]


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_trains_and_evaluates(ray_local: None, variant: str) -> None:
    penalty_on, bidirectional_on = VARIANTS[variant]
    exp = load_config(
        None,
        [*TINY, f"penalty.enabled={penalty_on}", f"curriculum.bidirectional={bidirectional_on}"],
    )
    reports = []
    result = train(exp, on_iteration=reports.append)

    assert reports == result.history
    assert result.history[-1].env_steps >= 500
    assert [r.iteration for r in result.history] == list(range(1, len(result.history) + 1))
    assert result.evaluation.episodes == 10
    assert_grid_evaluation(result.evaluation, exp)

    last = result.history[-1].metrics
    assert metrics.result_key(metrics.SUCCESS_RATE) in last
    assert metrics.result_key(metrics.RAW_RETURN_MEAN) in last
    # PPO computes the penalty on the learner, from whole episodes.
    penalty_key = metrics.learner_key(metrics.PENALTY_TOTAL)
    if penalty_on:
        # A policy trained for 500 steps leaves the reference: P_total is strictly positive.
        assert last[penalty_key] > 0.0
        # Every 256-step batch holds whole episodes (time limit 40), so the learner logged their
        # returns; shaped by ρ · p_t > 0, the adjusted return is strictly below the raw one.
        adjusted = last[metrics.learner_key(metrics.ADJUSTED_RETURN_MEAN)]
        assert adjusted < last[metrics.learner_key(metrics.RAW_RETURN_MEAN)]
    else:
        assert penalty_key not in last
    reverse_share = last[metrics.result_key(metrics.REVERSE_EPISODE_FRACTION)]
    if bidirectional_on:
        assert 0.0 < reverse_share < 1.0
    else:
        assert reverse_share == 0.0


def test_cli_train_records_the_run_in_mlflow(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    overrides = [arg for item in TINY if not item.startswith("tracking") for arg in ("--set", item)]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "bidirpen_ray.cli",
            "train",
            "--variant",
            "penalty_bidirectional",
            "--tracking-uri",
            uri,
            *overrides,
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    printed = re.search(r"success rate (\d\.\d{4}) over 10 evaluation episodes", proc.stdout)
    assert printed is not None, proc.stdout[-2000:]

    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("bidirpen")
    assert experiment is not None
    runs = client.search_runs([experiment.experiment_id])
    assert len(runs) == 1
    run = runs[0]
    assert run.data.params["penalty.enabled"] == "True"
    assert run.data.tags["variant"] == "penalty_bidirectional"
    # MLflow holds the very evaluation the CLI printed, and its numbers agree with the grid.
    assert round(run.data.metrics[metrics.EVAL_SUCCESS_RATE], 4) == float(printed.group(1))
    assert_grid_evaluation_metrics(run.data.metrics, episodes=10)
    history = client.get_metric_history(run.info.run_id, metrics.result_key(metrics.SUCCESS_RATE))
    assert len(history) >= 1
