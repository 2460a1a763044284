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

import json
import logging
import os
import signal
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ray import tune
from ray.tune import PlacementGroupFactory

from bidirpen_ray import metrics
from bidirpen_ray.config.demos import with_absolute_demo_paths
from bidirpen_ray.config.loader import config_to_yaml
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.runtime.bridge import trial_resources
from bidirpen_ray.runtime.demos import prepare_demos
from bidirpen_ray.tracking import tune_runs
from bidirpen_ray.tracking.store_check import absolute_tracking_uri
from bidirpen_ray.tune.continuation import (
    CONTINUE_FROM_KEY,
    continuation_sources,
    read_sources,
    write_sources,
)
from bidirpen_ray.tune.preemption import REQUEST_KEY, PreemptionGuard, request_path
from bidirpen_ray.tune.search_space import VARIANT_KEY, experiment_for, to_tune_space
from bidirpen_ray.tune.trainable import (
    EXPERIMENT_KEY,
    FINAL_RESULTS_KEY,
    PARAMS_KEY,
    run_trial,
    trial_experiment,
)

logger = logging.getLogger(__name__)

Job = Literal["tune", "ablation"]

#: The file in a job's experiment folder naming the MLflow store its trials record to (``null``:
#: tracking off), written when the job starts and compared when it is resumed.
TRACKING_STORE_FILE = "bidirpen_tracking_store.json"


class ResumeStoreError(ValueError):
    """A resume would record to another MLflow store than the job's (message names both)."""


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
        return trial_resources(trial_experiment(trial_config))

    return tune.with_resources(run_trial, resources)


def _param_space(
    exp: ExperimentConfig, job: Job, sources: dict[str, str] | None = None
) -> dict[str, Any]:
    base = exp.model_dump(mode="json")
    results = str(experiment_path(exp, job) / "final_results")
    request = str(request_path(experiment_path(exp, job)))
    if job == "tune":
        return {
            EXPERIMENT_KEY: base,
            PARAMS_KEY: to_tune_space(exp),
            FINAL_RESULTS_KEY: results,
            REQUEST_KEY: request,
        }
    ab = exp.ablation
    return {
        EXPERIMENT_KEY: base,
        FINAL_RESULTS_KEY: results,
        REQUEST_KEY: request,
        CONTINUE_FROM_KEY: dict(sources or {}),
        PARAMS_KEY: {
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
            time_attr=metrics.TUNE_TRAINING_ITERATION,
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
    progress: Any | None = None,
    continue_from: Sequence[Path] = (),
) -> JobResult:
    """Run (or resume) the tune or ablation job of ``exp`` to the end.

    The steps, in order: resolve the demo paths against the driver's folder
    (:func:`~bidirpen_ray.config.demos.with_absolute_demo_paths`), prepare the demos once on
    the driver (:func:`prepare_job_demos`), open
    the MLflow parent run (:func:`_open_parent_run`), build or restore the Tuner with its
    callbacks (:func:`_build_tuner`), fit it with the signal handlers restored afterwards
    (:func:`_fit`), summarise the trials (:func:`summarize_trials`), and for a tune job choose the
    best trial on the Pareto front (:func:`choose_best`) and write its experiment
    (:func:`write_best_config`).

    Args:
        exp: The validated experiment (its ``tune`` / ``ablation`` sections drive the job).
        job: ``"tune"`` or ``"ablation"``.
        resume: Continue the interrupted job at :func:`experiment_path` (``Tuner.restore``).
        best_config_out: Where the tune job writes the best experiment's YAML.
        progress: Extra Tune callback (the CLI's live progress).
        continue_from: Ablation folders of earlier jobs whose trials this job's trials continue
            (``tune/continuation.py``); on ``resume`` the job's own record of them is used.

    Raises:
        ValueError: ``resume`` without a restorable experiment at the path;
            :class:`~bidirpen_ray.tune.continuation.ContinuationError` for ``continue_from``.
    """
    _silence_tune_console()
    exp = with_absolute_demo_paths(exp)  # the trials' working folders are not the driver's
    exp = with_absolute_tracking_uri(exp)
    path = experiment_path(exp, job)
    if continue_from and job != "ablation":
        raise ValueError("--continue-from continues ablation trials; a tune job has none to match")
    if resume:
        check_resume_store(exp, job)
        sources = read_sources(path)
    else:
        sources = continuation_sources(exp, continue_from) if continue_from else {}
        record_tracking_store(exp, path)
        if sources:
            write_sources(path, sources)
    prepare_job_demos(exp, job)
    parent_id = _open_parent_run(exp, job, path, resume)
    guard = PreemptionGuard(request_path(path), exp.tune.preempt_grace_s)
    callbacks = [*_recorders(exp, job, parent_id), *([] if progress is None else [progress]), guard]
    tuner = _build_tuner(exp, job, path, callbacks, resume, sources)
    grid, guard = _fit(tuner, guard, exp, parent_id)
    trials = summarize_trials(grid)
    if guard.interrupted:
        logger.warning("%s %s stopped by %s; state in %s", job, exp.name, guard.received, path)
        return JobResult(
            job, exp.name, str(path), parent_id, trials, None, None, [], interrupted=True
        )
    if job != "tune":
        return JobResult(job, exp.name, str(path), parent_id, trials, None, None, [])
    pareto, best = choose_best(trials, objectives(exp))
    best_path = None
    if best is not None:
        best_path = write_best_config(exp, best, best_config_out or path / "best.yaml")
        if parent_id is not None:
            tune_runs.log_text(
                exp.tracking.tracking_uri, parent_id, best_path.read_text(), "best.yaml"
            )
    best_params = None if best is None else best.params
    return JobResult(job, exp.name, str(path), parent_id, trials, best_params, best_path, pareto)


def with_absolute_tracking_uri(exp: ExperimentConfig) -> ExperimentConfig:
    """``exp`` with a relative SQLite / file-store tracking URI resolved against this process's
    working folder (:func:`~bidirpen_ray.tracking.store_check.absolute_tracking_uri`)."""
    uri = absolute_tracking_uri(exp.tracking.tracking_uri)
    tracking = exp.tracking.model_copy(update={"tracking_uri": uri})
    return exp.model_copy(update={"tracking": tracking})


def _job_store(exp: ExperimentConfig) -> str | None:
    return absolute_tracking_uri(exp.tracking.tracking_uri) if exp.tracking.enabled else None


def record_tracking_store(exp: ExperimentConfig, path: Path) -> None:
    """Write :data:`TRACKING_STORE_FILE` into the job's experiment folder ``path``."""
    path.mkdir(parents=True, exist_ok=True)
    (path / TRACKING_STORE_FILE).write_text(json.dumps({"tracking_uri": _job_store(exp)}) + "\n")


def check_resume_store(exp: ExperimentConfig, job: Job) -> None:
    """Refuse a resume that would record elsewhere than the job's MLflow store.

    A restored Tuner records through the recorder pickled with the job's first run, so the job's
    trials go on writing to *its* store whatever this resume names; the parent run, though, is
    looked up in the store named now. A resume naming another store (another ``--tracking-uri``,
    a relative ``sqlite:///`` URI from another folder, tracking switched on or off) would split
    the job's records between two stores, so it is refused before anything starts. Jobs started
    before the store was written down are not checked.

    Raises:
        ResumeStoreError: The stores differ (the message says which ``--tracking-uri`` to pass).
    """
    marker = experiment_path(exp, job) / TRACKING_STORE_FILE
    if not marker.exists():
        return
    try:
        stored = json.loads(marker.read_text())["tracking_uri"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ResumeStoreError(
            f"{marker} cannot be read ({type(err).__name__}: {err}); it names the MLflow store "
            "this job records to. Put it back, or delete it to resume without this check"
        ) from None
    current = _job_store(exp)
    if stored == current:
        return
    command = "bidirpen tune" if job == "tune" else "bidirpen ablate"
    was = "with --no-tracking" if stored is None else f"recording to the MLflow store {stored}"
    now = "with tracking off" if current is None else f"would record to {current}"
    fix = "--no-tracking" if stored is None else f"--tracking-uri {stored}"
    raise ResumeStoreError(
        f"{job} {exp.name} was started {was} ({marker}); this resume {now}. Resume it with "
        f"`{command} ... --resume {fix}`, so that its records stay in one store"
    )


def can_resume(exp: ExperimentConfig, job: Job) -> bool:
    """Whether :func:`experiment_path` holds a Tune experiment that ``resume=True`` continues."""
    return bool(tune.Tuner.can_restore(str(experiment_path(exp, job))))


def _silence_tune_console() -> None:
    """Keep Tune off the terminal: its new console output prints a header and paths even at
    ``verbose=0``, the legacy reporter honours ``verbose=0``. The CLI draws the progress."""
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")


def prepare_job_demos(exp: ExperimentConfig, job: Job) -> None:
    """Make (or validate) the demos on the driver once, before any trial starts, so concurrent
    trials find the file made instead of all making it at once (they only validate it).

    The candidates are the job's experiment and, for an ablation, every algorithm × variant of
    its grid (the demo file depends on the task only, so the first that needs demos makes it).
    """
    if job == "ablation":
        base = exp.model_dump(mode="json")
        candidates = [
            experiment_for(base, {"algorithm.name": algorithm, VARIANT_KEY: variant})
            for algorithm in exp.ablation.algorithms
            for variant in exp.ablation.variants
        ]
    else:
        candidates = [exp]
    for candidate in candidates:
        if prepare_demos(candidate) is not None:
            return


def _open_parent_run(exp: ExperimentConfig, job: Job, path: Path, resume: bool) -> str | None:
    """The job's MLflow parent run (found again on resume), or ``None`` with tracking off."""
    if not exp.tracking.enabled:
        return None
    return tune_runs.parent_run(
        exp, job=job, name=exp.name, experiment_path=str(path), resume=resume
    )


def _recorders(exp: ExperimentConfig, job: Job, parent_id: str | None) -> list[Any]:
    """The driver-side MLflow recorder of the trials (none with tracking off)."""
    if parent_id is None:
        return []
    return [
        tune_runs.TrialRunRecorder(
            exp.tracking.tracking_uri,
            exp.tracking.experiment_name,
            parent_id,
            job,
            trial_experiment,
        )
    ]


def _build_tuner(
    exp: ExperimentConfig,
    job: Job,
    path: Path,
    callbacks: list[Any],
    resume: bool,
    sources: dict[str, str] | None = None,
) -> tune.Tuner:
    """A new Tuner for the job, or the interrupted one at ``path`` restored (``resume``);
    ``sources``: the checkpoints its trials continue from (``tune/continuation.py``)."""
    if resume:
        if not tune.Tuner.can_restore(str(path)):
            raise ValueError(f"nothing to resume at {path}: no Tune experiment state there")
        # The saved state holds the run config with its callbacks (the MLflow recorder finds
        # its parent and child runs again by tag; see tracking/tune_runs.py).
        return tune.Tuner.restore(
            str(path),
            trainable=_trainable(exp),
            resume_unfinished=True,
            resume_errored=True,
            param_space=_param_space(exp, job, sources),
        )
    run_config = tune.RunConfig(
        name=path.name,
        storage_path=str(path.parent),
        failure_config=tune.FailureConfig(max_failures=exp.tune.max_failures),
        checkpoint_config=tune.CheckpointConfig(num_to_keep=exp.tune.checkpoints_to_keep),
        callbacks=callbacks,
        verbose=0,
    )
    return tune.Tuner(
        _trainable(exp),
        param_space=_param_space(exp, job, sources),
        tune_config=_tune_config(exp, job),
        run_config=run_config,
    )


def _fit(
    tuner: tune.Tuner, guard: PreemptionGuard, exp: ExperimentConfig, parent_id: str | None
) -> tuple[Any, PreemptionGuard]:
    """``Tuner.fit`` with this process's SIGUSR1 / SIGTERM handlers put back afterwards and the
    parent run ended (``FINISHED``, ``FAILED``, or ``KILLED`` when a signal stopped it).

    Returns:
        The result grid and the preemption guard that was in use (a restored run uses the one
        pickled with its first run's callbacks).
    """
    status = "FAILED"
    PreemptionGuard.active = None
    # Tune (SIGUSR1) and the guard (SIGUSR1, SIGTERM) install handlers for the run only.
    handlers = {s: signal.getsignal(s) for s in (signal.SIGUSR1, signal.SIGTERM)}
    try:
        grid = tuner.fit()
        guard = PreemptionGuard.active or guard
        status = "KILLED" if guard.interrupted else "FAILED" if grid.num_errors else "FINISHED"
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        if parent_id is not None:
            try:
                tune_runs.finish_parent(exp.tracking.tracking_uri, parent_id, status)
            except Exception as err:  # the server is away: the trials' records say more
                logger.warning("could not mark MLflow parent run %s %s: %s", parent_id, status, err)
    return grid, guard


def summarize_trials(grid: Any) -> list[TrialSummary]:
    """One :class:`TrialSummary` per trial of a result grid, from its last result."""
    trials = []
    for result in grid:
        last = result.metrics or {}
        trials.append(
            TrialSummary(
                trial_id=str(last.get(metrics.TUNE_TRIAL_ID, "")),
                params=dict((result.config or {}).get(PARAMS_KEY) or {}),
                status="error" if result.error else "done",
                score=last.get(metrics.SCORE),
                evaluated=bool(last.get(metrics.TRIAL_DONE, False)),
                last=dict(last),
            )
        )
    return trials


def objectives(exp: ExperimentConfig) -> list[tuple[str, str]]:
    """``(metric, mode)`` of the search: ``tune.objectives``, else ``tune.metric`` alone."""
    return [(o.metric, o.mode) for o in exp.tune.objectives or []] or [
        (exp.tune.metric, exp.tune.mode)
    ]


def choose_best(
    trials: Sequence[TrialSummary], objectives: Sequence[tuple[str, str]]
) -> tuple[list[TrialSummary], TrialSummary | None]:
    """The Pareto front of the finished trials that report every objective, and its member best
    on the first objective (``None`` when no trial qualifies)."""
    scored = [
        t
        for t in trials
        if t.status == "done" and all(t.last.get(m) is not None for m, _ in objectives)
    ]
    pareto = pareto_front(scored, objectives)
    if not pareto:
        return pareto, None
    metric, mode = objectives[0]
    sign = 1.0 if mode == "max" else -1.0
    return pareto, max(pareto, key=lambda t: sign * float(t.last[metric]))


def write_best_config(exp: ExperimentConfig, best: TrialSummary, path: Path) -> Path:
    """Write the best trial's experiment to ``path`` as a YAML ``bidirpen train`` runs as is."""
    best_exp = experiment_for(exp.model_dump(mode="json"), best.params)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        f"# Best trial of `bidirpen tune` {exp.name} ("
        + ", ".join(f"{m} = {float(best.last[m]):.4f}" for m, _ in objectives(exp))
        + f"); train it with: bidirpen train --config {path}\n"
        + config_to_yaml(best_exp)
    )
    return path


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
