"""The Tune trial: train one experiment, report every iteration, evaluate at the end.

A function trainable (not RLlib's ``Algorithm`` as a Trainable) because a trial must end with the
protocol's evaluation (DESIGN.md "Experiment protocol") and report a ``score`` ASHA can compare
mid-way: the training success rate while training, the evaluation success rate at the end.

Checkpoints (every ``tune.checkpoint_every`` iterations and at the end) hold the RLlib algorithm
and the trial's progress, so ``Tuner.restore`` and ``FailureConfig`` retries resume a trial where
it stopped instead of starting it over.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import tempfile
from pathlib import Path
from typing import Any

import ray
from ray import tune

from bidirpen_ray import metrics
from bidirpen_ray.tune.preemption import CHECKPOINT_KEY, REQUEST_KEY, checkpoint_requested
from bidirpen_ray.tune.search_space import experiment_for

logger = logging.getLogger(__name__)

#: Reported every iteration: the metric ASHA and Optuna see (see the module docstring).
SCORE = "score"
#: Reported every iteration: the episode penalty P_total (learner side for PPO, env side for
#: SAC / RLPD; 0 with the penalty off), the second objective of a multi-objective search.
PENALTY_COST = "penalty_cost"
#: Reported once, on the trial's last result.
DONE_KEY = "trial_done"
#: Set on a result that repeats a finished trial's final result (see ``run_trial``).
REPLAYED_KEY = "replayed_final_result"
#: Reported every iteration: the trial's own iteration count, continued across restores.
ITERATION_KEY = "trial_iteration"
#: Reported every iteration: the Ray node the trial runs on (and its host), for cluster runs.
NODE_ID_KEY = "ray_node_id"
HOSTNAME_KEY = "hostname"
#: Reported every iteration: the Ray nodes of the trial's remote EnvRunners and remote learners
#: (comma-separated node ids, one per actor; empty when they run inside the trial's process).
ENV_RUNNER_NODES_KEY = "env_runner_node_ids"
LEARNER_NODES_KEY = "learner_node_ids"
#: The placement keys, tagged on the trial's MLflow run (``tracking.tune_runs``).
PLACEMENT_KEYS = (NODE_ID_KEY, HOSTNAME_KEY, ENV_RUNNER_NODES_KEY, LEARNER_NODES_KEY)
#: Env var for fault-injection tests: a trial whose params match fails once, before training.
FAIL_ONCE_ENV = "BIDIRPEN_FAIL_ONCE_DIR"

_STATE_FILE = "bidirpen_trial.json"
#: Trial config key of the folder holding each finished trial's final result (by trial id).
FINAL_RESULTS_KEY = "final_results_dir"
_ALGO_DIR = "algorithm"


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
    return {ENV_RUNNER_NODES_KEY: ",".join(runners), LEARNER_NODES_KEY: ",".join(learners)}


def run_trial(config: dict[str, Any]) -> None:
    """Tune entry point.

    ``config = {"experiment": dict, "params": {dotted: value}, "final_results_dir": str}``.
    """
    from bidirpen_ray.config.bridge import build_algorithm_config, env_config_for
    from bidirpen_ray.curriculum.callback import CURRICULUM_KEY
    from bidirpen_ray.demos.cache import ensure_demos
    from bidirpen_ray.training import evaluate_module, iteration_report

    exp = experiment_for(config["experiment"], config.get("params") or {})
    context = tune.get_context()
    _maybe_fail_once(context.get_trial_name())
    # In the job's own folder (the trial's working folder is per Ray session, not persistent).
    final_file = Path(config[FINAL_RESULTS_KEY]) / f"{context.get_trial_id()}.json"
    if final_file.exists():
        # The trial had finished, but the driver died before Tune's experiment state recorded
        # it (SIGKILL): hand back the final result instead of training and evaluating again.
        tune.report({**json.loads(final_file.read_text()), REPLAYED_KEY: True})
        return
    if env_config_for(exp)[CURRICULUM_KEY]:
        ensure_demos(exp)  # made on the driver by run_job; this validates the file
    iteration = 0
    checkpoint = tune.get_checkpoint()
    state: dict[str, Any] = {}
    if checkpoint is not None:
        with checkpoint.as_directory() as directory:
            state = json.loads((Path(directory) / _STATE_FILE).read_text())
    algo = build_algorithm_config(exp).build_algo()
    if checkpoint is not None:
        with checkpoint.as_directory() as directory:
            algo.restore_from_path(str(Path(directory) / _ALGO_DIR))
        iteration = int(state["iteration"])
        logger.info("trial %s resumed at iteration %d", context.get_trial_name(), iteration)
    every = exp.tune.checkpoint_every
    request = Path(config[REQUEST_KEY]) if config.get(REQUEST_KEY) else None
    answered: set[str] = set()
    where = {
        NODE_ID_KEY: _node_id(),
        HOSTNAME_KEY: socket.gethostname(),
    }
    try:
        while True:
            result = algo.train()
            iteration += 1
            report = iteration_report(iteration, result, 0.0)
            done = report.env_steps >= exp.stop.env_steps or (
                exp.stop.iterations is not None and iteration >= exp.stop.iterations
            )
            values: dict[str, Any] = {
                **report.metrics,
                "env_steps": report.env_steps,
                metrics.SUCCESS_RATE: report.success_rate,
                # No finished episode yet reads as 0, so ASHA can still rank the trial.
                SCORE: 0.0 if math.isnan(report.success_rate) else report.success_rate,
                PENALTY_COST: _penalty_cost(report.metrics),
                DONE_KEY: False,
                CHECKPOINT_KEY: False,
                ITERATION_KEY: iteration,
                **where,
                # Asked every iteration: restarted EnvRunners may come back on other nodes.
                **remote_placement(algo),
            }
            if done:
                module = algo.get_module()
                if module is None:
                    raise RuntimeError("the algorithm has no default RLModule to evaluate")
                evaluation = evaluate_module(module, exp)
                values.update(evaluation.as_metrics())
                values[SCORE] = evaluation.success_rate
                values[DONE_KEY] = True
            if not done and checkpoint_requested(request, answered):
                values[CHECKPOINT_KEY] = True  # the job is being stopped (preemption.py)
            if done or iteration % every == 0 or values[CHECKPOINT_KEY]:
                with tempfile.TemporaryDirectory() as tmp:
                    algo.save_to_path(str(Path(tmp) / _ALGO_DIR))
                    (Path(tmp) / _STATE_FILE).write_text(json.dumps({"iteration": iteration}))
                    if done:
                        final_file.parent.mkdir(parents=True, exist_ok=True)
                        final_file.write_text(json.dumps(_json_safe(values)))
                    tune.report(values, checkpoint=tune.Checkpoint.from_directory(tmp))
            else:
                tune.report(values)
            if done:
                break
    finally:
        algo.stop()
