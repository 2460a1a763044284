"""Running a Tune job (a search or an ablation) from the CLI: its options, checks and outcome.

The experiment commands (:mod:`bidirpen_ray.cli.experiments`) share these steps: the config and
its search space checked, ``--resume`` / ``--auto-resume`` / ``--continue-from`` checked against
the job's storage before Ray starts, a live bar over the trials, and a job stopped by a signal
ending with how to continue it (exit status ``PREEMPTED_EXIT``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click
from rich.table import Table

from bidirpen_ray.cli.common import (
    CONFIG_HELP,
    SET_HELP,
    check_tracking,
    flag_overrides,
    load_experiment,
    print_error,
    quiet_libraries,
    require_installed,
    stdout,
    user_error,
)
from bidirpen_ray.config import ConfigError, ExperimentConfig

if TYPE_CHECKING:
    from bidirpen_ray.tune.runner import Job, JobResult

logger = logging.getLogger(__name__)

CommandFunction = TypeVar("CommandFunction", bound=Callable[..., Any])

_JOB_OPTIONS = (
    click.option("--config", "config", type=click.Path(path_type=Path), help=CONFIG_HELP),
    click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help=SET_HELP),
    click.option("--resume", is_flag=True, help="Continue the interrupted job (Tuner.restore)."),
    click.option(
        "--auto-resume",
        is_flag=True,
        help="Continue the job if its storage holds one, else start it (batch scripts).",
    ),
    click.option("--tracking-uri", help="MLflow tracking URI (default: sqlite:///mlflow.db)."),
    click.option("--no-tracking", is_flag=True, help="Do not record in MLflow."),
)


def job_options(func: CommandFunction) -> CommandFunction:
    """The options every job command takes: --config, --set, --resume, --auto-resume,
    --tracking-uri, --no-tracking (in that order in ``--help``)."""
    for option in reversed(_JOB_OPTIONS):
        func = option(func)
    return func


def load_job_config(
    config: Path | None, overrides: tuple[str, ...], tracking_uri: str | None, no_tracking: bool
) -> ExperimentConfig:
    """The job's experiment, its task installed, its tracking store and search space checked."""
    extra = flag_overrides(None, None, None, None, None, tracking_uri, no_tracking)
    exp = load_experiment(config, overrides, extra)
    require_installed(exp)
    if exp.tracking.enabled:
        check_tracking(exp.tracking.tracking_uri, create=True)
    from bidirpen_ray.tune.search_space import check_search_space

    try:
        check_search_space(exp, str(config) if config else "<defaults>")
    except ConfigError as err:
        raise user_error(str(err)) from None
    return exp


def run_job(
    exp: ExperimentConfig,
    job: Job,
    resume: bool,
    auto_resume: bool,
    config: Path | None,
    best_out: Path | None = None,
    continue_from: tuple[Path, ...] = (),
) -> JobResult:
    """Run (or resume) ``job`` of ``exp`` to its end; a signal's stop exits ``PREEMPTED_EXIT``."""
    from bidirpen_ray.cli.progress import TrialProgress
    from bidirpen_ray.demos.motion_planning import DemoGenerationError
    from bidirpen_ray.tracking.tune_runs import TrackingOutageError
    from bidirpen_ray.training import ensure_ray
    from bidirpen_ray.tune import runner
    from bidirpen_ray.tune.preemption import PREEMPTED_EXIT

    if job == "ablation":
        ab = exp.ablation
        total = len(ab.algorithms) * len(ab.variants) * len(ab.seeds)
    else:
        total = exp.tune.num_samples
    if auto_resume and not resume:
        resume = runner.can_resume(exp, job)
        logger.info("--auto-resume: %s", "resuming" if resume else "nothing to resume, starting")
    elif resume and not runner.can_resume(exp, job):
        saved = runner.experiment_path(exp, job)
        raise user_error(
            f"nothing to resume at {saved}: no Tune experiment state there (same --config, --set "
            "name=... and tune.storage_path as the run to continue?)"
        )
    if resume:
        try:
            runner.check_resume_store(exp, job)
        except runner.ResumeStoreError as err:
            raise user_error(str(err)) from None
    if continue_from:
        _check_continuation(exp, job, resume, continue_from)
    quiet_libraries(
        "ray.rllib", "ray.tune", "optuna", *(["mlflow"] if exp.tracking.enabled else [])
    )
    ensure_ray()
    try:
        result = runner.run_job(
            exp,
            job,
            resume=resume,
            best_config_out=best_out,
            progress=None if resume else TrialProgress(total, f"{job} {exp.name}"),
            continue_from=continue_from,
        )
    except (ValueError, DemoGenerationError) as err:
        raise user_error(str(err)) from None
    except TrackingOutageError as err:
        print_error(str(err))
        raise click.exceptions.Exit(1) from None
    if result.interrupted:
        command = "tune" if job == "tune" else "ablate"
        where = f" --config {config}" if config else ""
        saved = runner.experiment_path(exp, job)
        click.echo(
            f"{job} {exp.name} stopped by a signal; its state is saved in {saved}. "
            f"Continue it with: bidirpen {command}{where} --resume (same --set options)",
            err=True,
        )
        raise click.exceptions.Exit(PREEMPTED_EXIT)
    return result


def _check_continuation(
    exp: ExperimentConfig, job: Job, resume: bool, folders: tuple[Path, ...]
) -> None:
    """``--continue-from`` checked before Ray starts (``tune/continuation.py``): a new job's
    trials must each match a trial of the folders; a resumed job goes on from its own record."""
    from bidirpen_ray.config.demos import with_absolute_demo_paths
    from bidirpen_ray.tune.continuation import (
        ContinuationError,
        continuation_sources,
        read_sources,
    )
    from bidirpen_ray.tune.runner import experiment_path

    try:
        if resume:
            started = read_sources(experiment_path(exp, job))
            if not started:
                raise ContinuationError(
                    f"--continue-from: the job {exp.name} being resumed did not start from "
                    "another job's trials; resume it without --continue-from"
                )
            logger.info("resuming: the trials go on from their own checkpoints")
            return
        continuation_sources(with_absolute_demo_paths(exp), folders)
    except ContinuationError as err:
        raise user_error(str(err)) from None


def print_trials(result: JobResult) -> None:
    """The job's trials: parameters, status, score, whether the protocol evaluated them."""
    table = Table(title=f"{result.job} {result.name}: trials")
    for name in ("params", "status", "score", "evaluated"):
        table.add_column(name)
    for t in result.trials:
        score = "-" if t.score is None else f"{float(t.score):.3f}"
        table.add_row(str(t.params), t.status, score, "yes" if t.evaluated else "no (stopped)")
    stdout.print(table)


def mlflow_hint(exp: ExperimentConfig) -> None:
    """How to open the MLflow UI on a local (sqlite) tracking store."""
    uri = exp.tracking.tracking_uri
    if exp.tracking.enabled and uri.startswith("sqlite"):
        stdout.print(
            f"MLflow: .venv/bin/mlflow ui --backend-store-uri {uri} (then http://127.0.0.1:5000)"
        )
