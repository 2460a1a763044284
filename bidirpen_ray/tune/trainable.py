"""The Tune trial: the run loop of :class:`~bidirpen_ray.training.TrainingRun`, reported to Tune.

A function trainable (not RLlib's ``Algorithm`` as a Trainable) because a trial must end with the
protocol's evaluation (§V; docs/method.md "Evaluation protocol") and report a ``score`` ASHA can
compare mid-way: the training success rate while training, the evaluation success rate at the
end. The loop itself (build → train until stop → evaluate) is the one ``bidirpen train`` runs;
this module adds what only a trial does, per iteration: the Tune report (score, penalty cost,
placement), periodic and requested checkpoints (``tune/preemption.py``) and, at the end, the
final result kept on disk.

Checkpoints (every ``tune.checkpoint_every`` iterations and at the end) hold the RLlib algorithm
and the trial's progress (:meth:`TrainingRun.save`), so ``Tuner.restore`` and ``FailureConfig``
retries resume a trial where it stopped instead of starting it over; a truncated or corrupted
latest checkpoint falls back to the one before it (:func:`restore_latest_readable`). A trial of
``bidirpen ablate --continue-from`` first starts from the matching trial's checkpoint of an
earlier job (``tune/continuation.py``). The job's driver made the demos before the trials started
(``tune/runner.py``), so a trial's own preparation step only validates the file.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import ray
from ray import tune

from bidirpen_ray import metrics
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.training import (
    EvaluationResult,
    IterationReport,
    TrainingRun,
    progress_step,
)
from bidirpen_ray.tune.continuation import source_checkpoint
from bidirpen_ray.tune.preemption import (
    REQUEST_KEY,
    checkpoint_requested,
    hold_until_stopped,
)
from bidirpen_ray.tune.search_space import experiment_for

logger = logging.getLogger(__name__)

#: Env var for fault-injection tests: a trial whose params match fails once, before training.
FAIL_ONCE_ENV = "BIDIRPEN_FAIL_ONCE_DIR"
#: Trial config keys: the job's resolved experiment, the sampled point (dotted fields), and the
#: folder holding each finished trial's final result (by trial id).
EXPERIMENT_KEY = "experiment"
PARAMS_KEY = "params"
FINAL_RESULTS_KEY = "final_results_dir"


def trial_experiment(config: Mapping[str, Any]) -> ExperimentConfig:
    """The experiment of one trial: the job's experiment with the trial's sampled params."""
    return experiment_for(config[EXPERIMENT_KEY], config.get(PARAMS_KEY) or {})


def _maybe_fail_once(trial_name: str) -> None:
    """Fault injection for the retry test: raise the first time this trial runs."""
    marker_dir = os.environ.get(FAIL_ONCE_ENV)
    if not marker_dir:
        return
    marker = Path(marker_dir) / f"{trial_name}.failed"
    if not marker.exists():
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text("failed once\n")
        raise RuntimeError(f"injected failure of trial {trial_name} ({FAIL_ONCE_ENV})")


def _json_safe(values: dict[str, Any]) -> dict[str, Any]:
    """The strings, flags and finite numbers of a result (JSON has no NaN)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, bool | str):
            out[key] = value
        elif isinstance(value, int | float) and math.isfinite(float(value)):
            out[key] = float(value) if isinstance(value, float) else int(value)
    return out


def _penalty_cost(values: dict[str, float]) -> float:
    for key in (
        metrics.learner_key(metrics.PENALTY_TOTAL),
        metrics.result_key(metrics.PENALTY_TOTAL),
    ):
        value = values.get(key)
        if value is not None and math.isfinite(value):
            return float(value)
    return 0.0


def _node_id(_actor: Any = None) -> str:
    return str(ray.get_runtime_context().get_node_id())


def remote_placement(algo: Any) -> dict[str, str]:
    """Where ``algo``'s remote EnvRunners and learners run, as comma-separated node ids."""
    runners = algo.env_runner_group.foreach_env_runner(_node_id, local_env_runner=False)
    learners: list[str] = []
    if not algo.learner_group.is_local:
        learners = [r.get() for r in algo.learner_group.foreach_learner(_node_id)]
    return {
        metrics.ENV_RUNNER_NODES: ",".join(runners),
        metrics.LEARNER_NODES: ",".join(learners),
    }


def iteration_values(report: IterationReport, algo: Any, exp: ExperimentConfig) -> dict[str, Any]:
    """The result a trial reports to Tune for one iteration (before any evaluation)."""
    return {
        **report.metrics,
        metrics.ENV_STEPS: report.env_steps,
        metrics.PROGRESS_STEP: progress_step(exp, report),
        metrics.PROGRESS_UNIT: "steps" if exp.samples_env_steps else "iterations",
        metrics.SUCCESS_RATE: report.success_rate,
        # No finished episode yet reads as 0, so ASHA can still rank the trial.
        metrics.SCORE: 0.0 if math.isnan(report.success_rate) else report.success_rate,
        metrics.PENALTY_COST: _penalty_cost(report.metrics),
        metrics.TRIAL_DONE: False,
        metrics.PREEMPTION_CHECKPOINT: False,
        metrics.TRIAL_ITERATION: report.iteration,
        metrics.NODE_ID: _node_id(),
        metrics.HOSTNAME: socket.gethostname(),
        # Asked every iteration: restarted EnvRunners may come back on other nodes.
        **remote_placement(algo),
    }


def final_values(values: dict[str, Any], evaluation: EvaluationResult) -> dict[str, Any]:
    """The last iteration's result with the protocol's evaluation: ``score`` is its success."""
    return {
        **values,
        **evaluation.as_metrics(),
        metrics.SCORE: evaluation.success_rate,
        metrics.TRIAL_DONE: True,
    }


def _report_with_checkpoint(
    run: TrainingRun, values: dict[str, Any], final_file: Path | None
) -> None:
    """``tune.report`` with a checkpoint of ``run``; the final result also goes to ``final_file``
    (written before the report, so a driver that dies right after can replay it)."""
    with tempfile.TemporaryDirectory() as tmp:
        run.save(Path(tmp))
        if final_file is not None:
            final_file.parent.mkdir(parents=True, exist_ok=True)
            final_file.write_text(json.dumps(_json_safe(values)))
        tune.report(values, checkpoint=tune.Checkpoint.from_directory(tmp))


class CheckpointsUnreadableError(RuntimeError):
    """No checkpoint of the trial could be restored (message lists each one and why)."""


def _earlier_checkpoints(checkpoint: tune.Checkpoint) -> list[Path]:
    """The trial's other ``checkpoint_<n>`` folders before ``checkpoint``, newest first (Tune
    keeps the newest ``tune.checkpoints_to_keep``). Local or shared file systems only."""
    here = Path(checkpoint.path)
    if type(checkpoint.filesystem).__name__ != "LocalFileSystem" or not here.parent.is_dir():
        return []
    return sorted(
        (p for p in here.parent.glob("checkpoint_*") if p.is_dir() and p.name < here.name),
        reverse=True,
    )


def restore_latest_readable(run: TrainingRun, checkpoint: tune.Checkpoint) -> Path:
    """Restore ``run`` from ``checkpoint``, or, when that one is truncated or corrupted (a node
    died while writing it, a disk filled up), from the newest earlier checkpoint that loads.

    The trial then repeats the iterations after that checkpoint, and the run loop's state
    (iteration, env steps, curriculum) is the checkpoint's, so nothing is counted twice.

    Raises:
        CheckpointsUnreadableError: None of the trial's checkpoints loads.
    """
    failures: list[str] = []
    with checkpoint.as_directory() as directory:
        try:
            run.restore(Path(directory))
            return Path(checkpoint.path)
        except Exception as err:  # any unreadable file: pickle, msgpack, torch, json, missing
            failures.append(f"{checkpoint.path}: {type(err).__name__}: {err}")
            logger.warning("checkpoint %s is unreadable (%s); trying the one before", *failures)
    for earlier in _earlier_checkpoints(checkpoint):
        try:
            run.restore(earlier)
        except Exception as err:
            failures.append(f"{earlier}: {type(err).__name__}: {err}")
            logger.warning("checkpoint %s is unreadable too (%s)", earlier, err)
            continue
        logger.warning("resumed from %s, the newest checkpoint that loads", earlier)
        return earlier
    raise CheckpointsUnreadableError(
        "no checkpoint of this trial loads: " + "; ".join(f[:300] for f in failures)
    )


def run_trial(config: dict[str, Any]) -> None:
    """Tune entry point.

    ``config = {"experiment": dict, "params": {dotted: value}, "final_results_dir": str,
    "checkpoint_request_file": str}``.
    """
    exp = trial_experiment(config)
    context = tune.get_context()
    _maybe_fail_once(context.get_trial_name())
    # In the job's own folder (the trial's working folder is per Ray session, not persistent).
    final_file = Path(config[FINAL_RESULTS_KEY]) / f"{context.get_trial_id()}.json"
    if final_file.exists():
        # The trial had finished, but the driver died before Tune's experiment state recorded
        # it (SIGKILL): hand back the final result instead of training and evaluating again.
        tune.report({**json.loads(final_file.read_text()), metrics.REPLAYED_FINAL_RESULT: True})
        return
    every = exp.tune.checkpoint_every
    request = Path(config[REQUEST_KEY]) if config.get(REQUEST_KEY) else None
    answered: set[str] = set()
    checkpoint = tune.get_checkpoint()
    source = source_checkpoint(config)
    with TrainingRun(exp) as run:
        if checkpoint is not None:
            restore_latest_readable(run, checkpoint)
        elif source is not None:
            # First start of a trial of `ablate --continue-from`: the earlier job's trial.
            started = restore_latest_readable(run, tune.Checkpoint.from_directory(str(source)))
            logger.info("%s continues %s", context.get_trial_name(), started)
        for report in run.iterations():
            values = iteration_values(report, run.algorithm, exp)
            answering = None
            if report.last:
                values = final_values(values, run.evaluate())
            else:
                answering = checkpoint_requested(request, answered)
                values[metrics.PREEMPTION_CHECKPOINT] = answering is not None  # being stopped
            if (
                report.last
                or report.iteration % every == 0
                or values[metrics.PREEMPTION_CHECKPOINT]
            ):
                _report_with_checkpoint(run, values, final_file if report.last else None)
                if answering is not None and request is not None:
                    # Train no further: Tune would record that iteration, the stop would lose
                    # it, and the resumed trial would record it a second time.
                    hold_until_stopped(request, answering)
            else:
                tune.report(values)
