"""Build and run the Tune experiments of ``bidirpen tune`` and ``bidirpen ablate``.

* tune: ``OptunaSearch`` (seeded TPE) over ``tune.search_space``, ASHA (or FIFO), concurrency limit,
  ``FailureConfig`` retries, ``storage_path``; the best trial's experiment is written as a
  ready-to-train YAML.
* ablate: a grid (``tune.grid_search``) over algorithms × variants × seeds, every trial evaluated by
  the protocol, no early stopping (Table I needs every cell to run to the end).

Both resume with ``Tuner.restore`` (unfinished and errored trials continue from their
checkpoints) and record into MLflow through
:class:`~bidirpen_ray.tracking.tune_runs.TrialRunRecorder`.
"""

from __future__ import annotations

import logging
import os
import signal
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ray import tune
from ray.tune import PlacementGroupFactory

from bidirpen_ray.config.bridge import trial_resources
from bidirpen_ray.config.loader import config_to_yaml
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.tracking import tune_runs
from bidirpen_ray.tune.preemption import REQUEST_KEY, PreemptionGuard, request_path
from bidirpen_ray.tune.search_space import VARIANT_KEY, experiment_for, to_tune_space
from bidirpen_ray.tune.trainable import DONE_KEY, FINAL_RESULTS_KEY, SCORE, run_trial

logger = logging.getLogger(__name__)

Job = Literal["tune", "ablation"]


@dataclass(frozen=True)
class TrialSummary:
    """One trial's final state."""

    trial_id: str
    params: dict[str, Any]
    status: str
    score: float | None
    evaluated: bool
    last: dict[str, Any]


@dataclass(frozen=True)
class JobResult:
    """What a tune / ablation job produced."""

    job: Job
    name: str
    experiment_path: str
    parent_run_id: str | None
    trials: list[TrialSummary]
    best_params: dict[str, Any] | None
    best_config_path: Path | None
    pareto: list[TrialSummary]
    #: Stopped by SIGUSR1 / SIGTERM with its state saved; resume with ``resume=True``.
    interrupted: bool = False


def experiment_path(exp: ExperimentConfig, job: Job) -> Path:
    """``<storage_path>/<job>-<name>``: where Tune keeps this job's state."""
    return Path(exp.tune.storage_path).resolve() / f"{job}-{exp.name}"


def _trainable(exp: ExperimentConfig) -> Any:
    # Each trial reserves RLlib's own placement group for its config: 1 CPU for the trial's
    # process, 1 per remote EnvRunner and per remote learner (bridge.trial_resources). A single
    # bundle of 1 + n CPUs would leave the trial's EnvRunner actors no room inside its placement
    # group (they wait forever). Per trial, since a search may vary the counts.
    def resources(trial_config: dict[str, Any]) -> PlacementGroupFactory:
        return trial_resources(
            experiment_for(trial_config["experiment"], trial_config.get("params") or {})
        )

    return tune.with_resources(run_trial, resources)


def _param_space(exp: ExperimentConfig, job: Job) -> dict[str, Any]:
    base = exp.model_dump(mode="json")
    results = str(experiment_path(exp, job) / "final_results")
    request = str(request_path(experiment_path(exp, job)))
    if job == "tune":
        return {
            "experiment": base,
            "params": to_tune_space(exp),
            FINAL_RESULTS_KEY: results,
            REQUEST_KEY: request,
        }
    ab = exp.ablation
    return {
        "experiment": base,
        FINAL_RESULTS_KEY: results,
        REQUEST_KEY: request,
        "params": {
            "algorithm.name": tune.grid_search(list(ab.algorithms)),
            VARIANT_KEY: tune.grid_search(list(ab.variants)),
            "seed": tune.grid_search(list(ab.seeds)),
        },
    }


def trial_dirname(trial: Any) -> str:
    """A trial's folder: its name (``run_trial_<id>``), without Tune's default suffix of every
    config value (here the job's long file paths) and a timestamp."""
    return str(trial)


def _tune_config(exp: ExperimentConfig, job: Job) -> tune.TuneConfig:
    if job == "ablation":
        return tune.TuneConfig(
            max_concurrent_trials=exp.ablation.max_concurrent_trials,
            trial_dirname_creator=trial_dirname,
        )
    import optuna
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler
    from ray.tune.search.optuna import OptunaSearch

    t = exp.tune
    sampler = optuna.samplers.TPESampler(seed=exp.seed)
    if t.objectives:
        # Multi-objective: Optuna keeps the Pareto front; ASHA needs a single metric, so FIFO.
        searcher = OptunaSearch(
            metric=[o.metric for o in t.objectives],
            mode=[o.mode for o in t.objectives],
            sampler=sampler,
        )
        return tune.TuneConfig(
            search_alg=searcher,
            scheduler=FIFOScheduler(),
            num_samples=t.num_samples,
            max_concurrent_trials=t.max_concurrent_trials,
            trial_dirname_creator=trial_dirname,
        )
    searcher = OptunaSearch(metric=t.metric, mode=t.mode, sampler=sampler)
    scheduler: Any = (
        ASHAScheduler(
            time_attr="training_iteration",
            grace_period=t.grace_period,
            reduction_factor=t.reduction_factor,
        )
        if t.scheduler == "asha"
        else FIFOScheduler()
    )
    return tune.TuneConfig(
        search_alg=searcher,
        scheduler=scheduler,
        num_samples=t.num_samples,
        max_concurrent_trials=t.max_concurrent_trials,
        metric=t.metric,
        mode=t.mode,
        trial_dirname_creator=trial_dirname,
    )


def run_job(
    exp: ExperimentConfig,
    job: Job,
    *,
    resume: bool = False,
    best_config_out: Path | None = None,
    progress: Callable[[Any], None] | None = None,
) -> JobResult:
    """Run (or resume) the tune or ablation job of ``exp`` to the end.

    Args:
        exp: The validated experiment (its ``tune`` / ``ablation`` sections drive the job).
        job: ``"tune"`` or ``"ablation"``.
        resume: Continue the interrupted job at :func:`experiment_path` (``Tuner.restore``).
        best_config_out: Where the tune job writes the best experiment's YAML.
        progress: Extra Tune callback (the CLI's live table).

    Raises:
        ValueError: ``resume`` without a restorable experiment at the path.
    """
    # Tune's new console output prints its own header and paths even at verbose=0; the legacy
    # reporter honours verbose=0, and the CLI draws its own progress (TrialProgress).
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if not logger.isEnabledFor(logging.INFO):
        # MLflow resets its logger to INFO at import (schema-migration chatter).
        import mlflow  # noqa: F401

        for name in ("mlflow", "alembic"):
            logging.getLogger(name).setLevel(logging.WARNING)
    path = experiment_path(exp, job)
    _prepare_demos(exp, job)
    parent_id = None
    callbacks: list[Any] = []
    if exp.tracking.enabled:
        parent_id = tune_runs.parent_run(
            exp, job=job, name=exp.name, experiment_path=str(path), resume=resume
        )
        callbacks.append(
            tune_runs.TrialRunRecorder(
                exp.tracking.tracking_uri, exp.tracking.experiment_name, parent_id, job
            )
        )
    if progress is not None:
        callbacks.append(progress)
    guard = PreemptionGuard(request_path(path), exp.tune.preempt_grace_s)
    callbacks.append(guard)
    run_config = tune.RunConfig(
        name=path.name,
        storage_path=str(path.parent),
        failure_config=tune.FailureConfig(max_failures=exp.tune.max_failures),
        callbacks=callbacks,
        verbose=0,
    )
    if resume:
        if not tune.Tuner.can_restore(str(path)):
            raise ValueError(f"nothing to resume at {path}: no Tune experiment state there")
        # The saved state holds the run config with its callbacks (the MLflow recorder finds
        # its parent and child runs again by tag; see tracking/tune_runs.py).
        tuner = tune.Tuner.restore(
            str(path),
            trainable=_trainable(exp),
            resume_unfinished=True,
            resume_errored=True,
            param_space=_param_space(exp, job),
        )
    else:
        tuner = tune.Tuner(
            _trainable(exp),
            param_space=_param_space(exp, job),
            tune_config=_tune_config(exp, job),
            run_config=run_config,
        )
    status = "FAILED"
    PreemptionGuard.active = None
    # Tune (SIGUSR1) and the guard (SIGUSR1, SIGTERM) install handlers for the run only.
    handlers = {s: signal.getsignal(s) for s in (signal.SIGUSR1, signal.SIGTERM)}
    try:
        grid = tuner.fit()
        # A restored run uses the guard pickled with its first run's callbacks.
        guard = PreemptionGuard.active or guard
        status = "KILLED" if guard.interrupted else "FAILED" if grid.num_errors else "FINISHED"
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        if parent_id is not None:
            tune_runs.finish_parent(exp.tracking.tracking_uri, parent_id, status)
    trials = []
    for result in grid:
        last = result.metrics or {}
        params = dict((result.config or {}).get("params") or {})
        trials.append(
            TrialSummary(
                trial_id=str(last.get("trial_id", "")),
                params=params,
                status="error" if result.error else "done",
                score=last.get(SCORE),
                evaluated=bool(last.get(DONE_KEY, False)),
                last=dict(last),
            )
        )
    best_params = None
    best_path = None
    pareto: list[TrialSummary] = []
    if guard.interrupted:
        logger.warning("%s %s stopped by %s; state in %s", job, exp.name, guard.received, path)
        return JobResult(
            job, exp.name, str(path), parent_id, trials, None, None, [], interrupted=True
        )
    if job == "tune":
        objectives = [(o.metric, o.mode) for o in exp.tune.objectives or []] or [
            (exp.tune.metric, exp.tune.mode)
        ]
        scored = [
            t
            for t in trials
            if t.status == "done" and all(t.last.get(m) is not None for m, _ in objectives)
        ]
        pareto = pareto_front(scored, objectives)
        if pareto:
            # The front member best on the first objective.
            metric, mode = objectives[0]
            sign = 1.0 if mode == "max" else -1.0
            best = max(pareto, key=lambda t: sign * float(t.last[metric]))
            best_params = best.params
            best_path = best_config_out or path / "best.yaml"
            best_exp = experiment_for(exp.model_dump(mode="json"), best.params)
            best_path.parent.mkdir(parents=True, exist_ok=True)
            best_path.write_text(
                f"# Best trial of `bidirpen tune` {exp.name} ("
                + ", ".join(f"{m} = {float(best.last[m]):.4f}" for m, _ in objectives)
                + f"); train it with: bidirpen train --config {best_path}\n"
                + config_to_yaml(best_exp)
            )
            if parent_id is not None:
                from mlflow.tracking import MlflowClient

                client = MlflowClient(tracking_uri=exp.tracking.tracking_uri)
                client.log_text(parent_id, best_path.read_text(), "best.yaml")
    return JobResult(job, exp.name, str(path), parent_id, trials, best_params, best_path, pareto)


def can_resume(exp: ExperimentConfig, job: Job) -> bool:
    """Whether :func:`experiment_path` holds a Tune experiment that ``resume=True`` continues."""
    return bool(tune.Tuner.can_restore(str(experiment_path(exp, job))))


def _prepare_demos(exp: ExperimentConfig, job: Job) -> None:
    """Generate (or validate) ManiSkill demos once on the driver, not in every trial at once."""
    from bidirpen_ray.config.bridge import env_config_for
    from bidirpen_ray.curriculum.callback import CURRICULUM_KEY
    from bidirpen_ray.demos.cache import ensure_demos

    variants = exp.ablation.variants if job == "ablation" else [exp.variant]
    for variant in variants:
        candidate = experiment_for(exp.model_dump(mode="json"), {"variant": variant})
        if env_config_for(candidate)[CURRICULUM_KEY]:
            ensure_demos(candidate)
            return


def pareto_front(
    trials: Sequence[TrialSummary], objectives: Sequence[tuple[str, str]]
) -> list[TrialSummary]:
    """Trials not dominated on ``objectives`` (``(metric, "max" | "min")``); one objective
    gives the best trial(s)."""
    signed = [
        [float(t.last[m]) * (1.0 if mode == "max" else -1.0) for m, mode in objectives]
        for t in trials
    ]

    def dominated(i: int) -> bool:
        return any(
            all(b >= a for a, b in zip(signed[i], signed[j], strict=True))
            and any(b > a for a, b in zip(signed[i], signed[j], strict=True))
            for j in range(len(trials))
            if j != i
        )

    return [t for i, t in enumerate(trials) if not dominated(i)]
