"""The one run loop: prepare demos → build → train until stop → evaluate (§V; docs/method.md
"Evaluation protocol").

:class:`TrainingRun` is the loop ``bidirpen train`` runs (:meth:`TrainingRun.train`, or
:func:`train`) and every Tune trial runs (``tune/trainable.py``, which adds its per-iteration
report, checkpoints and restores through :meth:`TrainingRun.save` / :meth:`TrainingRun.restore`).
Its steps, in order:

1. :meth:`~TrainingRun.prepare`: the experiment's demos are made (first use) and validated once,
   in the run's own process, before anything is built (``runtime.demos.prepare_demos``; a Tune
   job makes them on its driver before its trials start, so concurrent trials only validate);
2. :meth:`~TrainingRun.build`: the RLlib algorithm of the experiment;
3. :meth:`~TrainingRun.iterations`: ``Algorithm.train()`` until ``exp.stop``, one
   :class:`IterationReport` per call (the caller's loop body is the per-iteration hook);
4. :meth:`~TrainingRun.evaluate`: the protocol's evaluation of the final policy on fresh episodes
   from the task's ordinary initial distribution with the deterministic policy.

Library code: it logs, and never draws on the terminal nor sets log levels (the CLI does both).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import ray
from ray.rllib.algorithms.algorithm import Algorithm

from bidirpen_ray import metrics
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.curriculum.callback import curriculum_callback
from bidirpen_ray.envs.batched import require_cuda
from bidirpen_ray.envs.registry import get_entry
from bidirpen_ray.evaluation import EvaluationResult, evaluate_module
from bidirpen_ray.runtime.bridge import build_algorithm_config, env_config_for
from bidirpen_ray.runtime.demos import prepare_demos
from bidirpen_ray.runtime.env_factory import make_single_training_env

logger = logging.getLogger(__name__)

#: A checkpoint of a run (:meth:`TrainingRun.save`): the RLlib algorithm's folder (weights,
#: optimizers and, for the off-policy algorithms, the replay) and the run's own progress (a JSON
#: file: iteration count, training seconds, next evaluation and the curricula's state).
ALGORITHM_DIR = "algorithm"
STATE_FILE = "bidirpen_trial.json"
#: Key of the curricula's state in ``STATE_FILE`` (None for a run without a curriculum).
CURRICULUM_STATE = "curriculum"


@dataclass(frozen=True)
class IterationReport:
    """What one ``Algorithm.train()`` call achieved (a row of the learning curve)."""

    iteration: int
    env_steps: int
    episode_return_mean: float
    success_rate: float
    seconds: float
    metrics: dict[str, float] = field(default_factory=dict)
    #: True on the iteration that reached ``exp.stop`` (the run's last one).
    last: bool = False


@dataclass(frozen=True)
class TrainResult:
    """Learning curve, final evaluation and wall time of one training run."""

    history: list[IterationReport]
    evaluation: EvaluationResult
    wall_seconds: float


def ensure_ray(num_cpus: int | None = None) -> None:
    """Start a local Ray instance unless one is already up (local mode = a 2-core laptop).

    ``ray.init`` sets the ``ray`` logger's level; it is given the level that logger already has,
    so whatever the application chose (the CLI quiets Ray unless ``--verbose``) stays in force.
    """
    if not ray.is_initialized():
        ray.init(
            num_cpus=num_cpus,
            include_dashboard=False,
            log_to_driver=False,
            logging_level=logging.getLogger("ray").getEffectiveLevel(),
        )


def progress_step(exp: ExperimentConfig, report: IterationReport) -> int:
    """The x axis of a run's curves (MLflow's step, the progress bar): sampled env steps, or the
    iteration for a run that samples none (:attr:`ExperimentConfig.samples_env_steps
    <bidirpen_ray.config.schema.ExperimentConfig.samples_env_steps>`)."""
    return report.env_steps if exp.samples_env_steps else report.iteration


def stop_reached(exp: ExperimentConfig, iteration: int, env_steps: int) -> bool:
    """``exp.stop``: enough sampled env steps, or (when set) enough iterations."""
    if env_steps >= exp.stop.env_steps:
        return True
    return exp.stop.iterations is not None and iteration >= exp.stop.iterations


class TrainingRun:
    """One experiment's run: prepare → build → train until ``exp.stop`` → evaluate.

    Used as::

        run = TrainingRun(exp)
        run.prepare(check_env=True)    # optional here (build() prepares): demos + an env check
        with run:                      # builds the algorithm; stops it on exit
            run.restore(folder)        # optional: continue from a save()
            for report in run.iterations():
                ...                    # per-iteration hook (progress, tune.report, save())
            evaluation = run.evaluate()

    :meth:`train` is exactly that, with a callback as the hook.
    """

    def __init__(self, exp: ExperimentConfig) -> None:
        self.exp = exp
        #: Iterations done, continued across :meth:`restore`.
        self.iteration = 0
        #: Wall seconds spent in ``Algorithm.train()`` (evaluations excluded), across restores.
        self.train_seconds = 0.0
        #: Env steps at which the next evaluation during training is due.
        self.next_evaluation = self.exp.evaluation.interval_env_steps or 0
        #: The demo file the run trains with (``None`` when it needs none), once prepared.
        self.demos: Path | None = None
        self._demos_prepared = False
        self._algo: Algorithm | None = None

    def prepare(self, *, check_env: bool = False) -> None:
        """Prepare the demos (the first call only); with ``check_env``, also build the training
        env once (before Ray starts, so an env / penalty mismatch is a plain error, not a
        worker's).

        Raises:
            DemoFileError: The configured demo file is missing or invalid.
            DemoGenerationError: Making the default demos failed.
            ValueError: The env cannot be built as configured (``check_env``), or the config
                asks for a GPU this machine lacks.
        """
        require_devices(self.exp)
        if not self._demos_prepared:
            self.demos = prepare_demos(self.exp)
            self._demos_prepared = True
        if check_env:
            make_single_training_env(env_config_for(self.exp)).close()

    def build(self) -> Algorithm:
        """Build the experiment's RLlib algorithm, after :meth:`prepare` (run here if not yet)."""
        if self._algo is not None:
            raise RuntimeError("this TrainingRun is built already; make a new one to start over")
        self.prepare()
        self._algo = build_algorithm_config(self.exp).build_algo()
        return self._algo

    @property
    def algorithm(self) -> Algorithm:
        """The built algorithm (:meth:`build` first)."""
        if self._algo is None:
            raise RuntimeError("the TrainingRun is not built yet: call build() or use `with run:`")
        return self._algo

    def stop(self) -> None:
        """Stop the algorithm (its EnvRunners and learners); a run not built does nothing."""
        if self._algo is not None:
            self._algo.stop()
            self._algo = None

    def __enter__(self) -> TrainingRun:
        self.build()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.stop()

    def save(self, folder: Path) -> None:
        """Write a checkpoint into ``folder``: the algorithm, the iteration count and the
        curricula's state (the driver's reverse pointers t_i and PLR scores, §III.C)."""
        self.algorithm.save_to_path(str(folder / ALGORITHM_DIR))
        callback = curriculum_callback(self.algorithm)
        (folder / STATE_FILE).write_text(
            json.dumps(
                {
                    "iteration": self.iteration,
                    "train_seconds": self.train_seconds,
                    "next_evaluation": self.next_evaluation,
                    CURRICULUM_STATE: None if callback is None else callback.state_dict(),
                }
            )
        )

    def restore(self, folder: Path) -> None:
        """Continue from a checkpoint :meth:`save` wrote into ``folder``.

        Raises:
            ValueError: The checkpoint's curriculum state does not fit this run's curricula
                (other demos or forward seeds).
        """
        state = json.loads((folder / STATE_FILE).read_text())
        self.algorithm.restore_from_path(str(folder / ALGORITHM_DIR))
        self.iteration = int(state["iteration"])
        self.train_seconds = float(state.get("train_seconds", 0.0))
        self.next_evaluation = int(state.get("next_evaluation", self.next_evaluation))
        callback = curriculum_callback(self.algorithm)
        curriculum = state.get(CURRICULUM_STATE)
        if callback is not None and curriculum is not None:
            callback.load_state_dict(curriculum, self.algorithm.env_runner_group)
        elif callback is not None:
            logger.warning(
                "%s: checkpoint %s holds no curriculum state (written before curricula were "
                "checkpointed); the curricula restart from the demos' ends",
                self.exp.name,
                folder,
            )
        logger.info("%s resumed at iteration %d", self.exp.name, self.iteration)

    def iterations(self) -> Iterator[IterationReport]:
        """``Algorithm.train()`` until ``exp.stop``: one report per call, the last one ``last``.

        With ``evaluation.interval_env_steps`` set, an iteration that crosses the next multiple
        of it also runs the protocol's evaluation (``evaluation.interval_episodes`` episodes)
        and carries its result in ``metrics`` (``metrics.PERIODIC_EVAL_*``); so does every
        ``evaluation.interval_iterations``-th iteration.
        """
        algo = self.algorithm
        while True:
            tick = time.perf_counter()
            result = algo.train()
            self.iteration += 1
            seconds = time.perf_counter() - tick
            self.train_seconds += seconds
            report = iteration_report(self.iteration, result, seconds)
            if stop_reached(self.exp, report.iteration, report.env_steps):
                report = dataclasses.replace(report, last=True)
            report.metrics.update(self._periodic_evaluation(report.env_steps))
            logger.info(
                "iteration %d: %d env steps, return %.3f, success %.2f (%.1fs)",
                report.iteration,
                report.env_steps,
                report.episode_return_mean,
                report.success_rate,
                report.seconds,
            )
            yield report
            if report.last:
                return

    def _periodic_evaluation(self, env_steps: int) -> dict[str, float]:
        interval = self.exp.evaluation.interval_env_steps
        every = self.exp.evaluation.interval_iterations
        by_steps = interval is not None and env_steps >= self.next_evaluation
        by_iterations = every is not None and self.iteration % every == 0
        if not (by_steps or by_iterations):
            return {}
        if interval is not None and by_steps:
            self.next_evaluation = (env_steps // interval + 1) * interval
        module = self.algorithm.get_module()
        if module is None:
            raise RuntimeError("the algorithm has no default RLModule to evaluate")
        result = evaluate_module(module, self.exp, self.exp.evaluation.interval_episodes)
        logger.info(
            "evaluation at iteration %d (%d env steps): success %.2f, return %.3f over %d episodes",
            self.iteration,
            env_steps,
            result.success_rate,
            result.return_mean,
            result.episodes,
        )
        return {
            metrics.PERIODIC_EVAL_SUCCESS_RATE: result.success_rate,
            metrics.PERIODIC_EVAL_RETURN_MEAN: result.return_mean,
            metrics.PERIODIC_EVAL_EPISODES: float(result.episodes),
            metrics.PERIODIC_EVAL_TRAIN_SECONDS: self.train_seconds,
        }

    def evaluate(self) -> EvaluationResult:
        """The protocol's evaluation of the algorithm's current policy (:func:`evaluate_module`)."""
        module = self.algorithm.get_module()
        if module is None:
            raise RuntimeError("the algorithm has no default RLModule to evaluate")
        return evaluate_module(module, self.exp)

    def train(self, on_iteration: Callable[[IterationReport], None] | None = None) -> TrainResult:
        """The whole loop in this process: prepare, start Ray if needed, build, train, evaluate.

        Args:
            on_iteration: Called after every training iteration (the CLI draws its progress bar
                and records MLflow metrics from it).
        """
        start = time.perf_counter()
        self.prepare()
        ensure_ray()
        history: list[IterationReport] = []
        with self:
            for report in self.iterations():
                history.append(report)
                if on_iteration is not None:
                    on_iteration(report)
            evaluation = self.evaluate()
        return TrainResult(history, evaluation, time.perf_counter() - start)


def train(
    exp: ExperimentConfig,
    on_iteration: Callable[[IterationReport], None] | None = None,
) -> TrainResult:
    """Train ``exp`` until ``exp.stop`` and evaluate the final policy (:meth:`TrainingRun.train`).

    Args:
        exp: A validated experiment.
        on_iteration: Called after every training iteration (progress reporting).
    """
    return TrainingRun(exp).train(on_iteration)


def _flatten_numbers(data: dict[str, Any], prefix: str) -> dict[str, float]:
    flat: dict[str, float] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat.update(_flatten_numbers(value, f"{prefix}{key}/"))
        elif (
            isinstance(value, int | float | np.floating)
            and not isinstance(value, bool)
            and "throughput" not in key
            and not key.startswith("num_")
        ):
            flat[f"{prefix}{key}"] = float(value)
    return flat


def iteration_report(iteration: int, result: dict[str, Any], seconds: float) -> IterationReport:
    """The report of one ``Algorithm.train()`` result (``last`` is the caller's to set)."""
    runners = result.get(metrics.ENV_RUNNERS, {})
    flat = {
        **_flatten_numbers(runners, f"{metrics.ENV_RUNNERS}/"),
        **_flatten_numbers(result.get(metrics.LEARNERS, {}), f"{metrics.LEARNERS}/"),
    }
    return IterationReport(
        iteration=iteration,
        env_steps=int(runners.get(metrics.RLLIB_ENV_STEPS_LIFETIME, 0)),
        episode_return_mean=float(runners.get(metrics.RLLIB_EPISODE_RETURN_MEAN, float("nan"))),
        success_rate=float(runners.get(metrics.SUCCESS_RATE, float("nan"))),
        seconds=seconds,
        metrics=flat,
    )


def require_devices(exp: ExperimentConfig) -> None:
    """Refuse, before anything is built, a run that asks for CUDA where torch sees none: the
    GPU simulator of a ManiSkill task, or a GPU learner (checked on the machine that runs the
    trial, so a cluster's GPU config still validates on a laptop).

    Raises:
        ValueError: naming the field and the CPU setting that works.
    """
    if exp.env.sim_backend == "gpu" and get_entry(exp.env.name).family == "maniskill":
        require_cuda("env.sim_backend: gpu")
    if exp.algorithm.num_gpus_per_learner > 0:
        require_cuda(f"algorithm.num_gpus_per_learner: {exp.algorithm.num_gpus_per_learner:g}")
