"""``bidirpen train``: one agent trained, then evaluated by the protocol, with a live bar."""

from __future__ import annotations

import contextlib
from contextlib import AbstractContextManager
from pathlib import Path
from typing import TYPE_CHECKING

import click
from rich.table import Table

from bidirpen_ray import metrics
from bidirpen_ray.cli.common import (
    CONFIG_HELP,
    SET_HELP,
    check_tracking,
    console,
    flag_overrides,
    load_experiment,
    quiet_libraries,
    require_installed,
    stdout,
    user_error,
)
from bidirpen_ray.config import ALGORITHM_NAMES, VARIANTS, ExperimentConfig

if TYPE_CHECKING:
    from bidirpen_ray.tracking.mlflow_run import RunRecorder
    from bidirpen_ray.training import IterationReport, TrainingRun

_POINTER_KEY = metrics.curriculum_key(metrics.REVERSE_MEAN_RELATIVE_POINTER)
_SOLVED_KEY = metrics.curriculum_key(metrics.REVERSE_SOLVED_FRACTION)


@click.command("train")
@click.option("--config", "config", type=click.Path(path_type=Path), help=CONFIG_HELP)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help=SET_HELP)
@click.option("--algo", type=click.Choice(ALGORITHM_NAMES), help="Algorithm (algorithm.name).")
@click.option(
    "--variant",
    type=click.Choice(list(VARIANTS)),
    help="Table I configuration: sets penalty.enabled and curriculum.bidirectional.",
)
@click.option(
    "--env",
    "env_name",
    metavar="NAME",
    help="Task (env.name): a name `bidirpen envs` lists, or any ManiSkill3 task id.",
)
@click.option("--seed", type=int, help="Experiment seed.")
@click.option("--env-steps", type=int, help="Stop after this many sampled env steps.")
@click.option("--tracking-uri", help="MLflow tracking URI (default: sqlite:///mlflow.db here).")
@click.option("--no-tracking", is_flag=True, help="Do not record the run in MLflow.")
def train(
    config: Path | None,
    overrides: tuple[str, ...],
    algo: str | None,
    variant: str | None,
    env_name: str | None,
    seed: int | None,
    env_steps: int | None,
    tracking_uri: str | None,
    no_tracking: bool,
) -> None:
    """Train one agent, then evaluate it by the protocol and print its success rate.

    Evaluation: `evaluation.episodes` (default 100) episodes from the task's ordinary initial
    distribution, deterministic policy, success counted at the episode's end.
    """
    extra = flag_overrides(algo, variant, env_name, seed, env_steps, tracking_uri, no_tracking)
    exp = load_experiment(config, overrides, extra)
    require_installed(exp)
    if exp.tracking.enabled:
        check_tracking(exp.tracking.tracking_uri, create=True)

    from bidirpen_ray.cli.progress import TrainProgress
    from bidirpen_ray.training import TrainingRun, progress_step

    quiet_libraries(*(["mlflow"] if exp.tracking.enabled else []))
    run = TrainingRun(exp)
    _preflight(run)
    if exp.samples_env_steps:
        total, unit = exp.stop.env_steps, "env steps"
    else:  # plain DP: validation requires stop.iterations
        total, unit = exp.stop.iterations or 0, "iterations"
    console.print(
        f"[bold]train[/] {exp.algorithm.name} · {exp.variant} · {exp.env.name} · seed {exp.seed}"
        f" · {total:,} {unit}"
    )
    with (
        _tracking(exp) as recorder,
        TrainProgress(console, total, unit.split()[-1]) as progress,
    ):

        def on_iteration(report: IterationReport) -> None:
            step = progress_step(exp, report)
            progress.update(report, step)
            if recorder is not None:
                recorder.log_metrics(report.metrics, step=step)

        result = run.train(on_iteration)
        if recorder is not None:
            last_step = progress_step(exp, result.history[-1]) if result.history else 0
            recorder.log_metrics(result.evaluation.as_metrics(), step=last_step)

    _print_learning_progress(result.history)
    ev = result.evaluation
    table = Table(title="Evaluation (deterministic policy, ordinary initial distribution)")
    for name in ("algorithm", "variant", "env", "episodes", "success rate", "return", "length"):
        table.add_column(name)
    table.add_row(
        exp.algorithm.name,
        exp.variant,
        exp.env.name,
        str(ev.episodes),
        f"{ev.success_rate:.2%}",
        f"{ev.return_mean:.3f}",
        f"{ev.episode_length_mean:.1f}",
    )
    stdout.print(table)
    stdout.print(
        f"success rate {ev.success_rate:.4f} over {ev.episodes} evaluation episodes, "
        f"mean return {ev.return_mean:.4f} ({result.wall_seconds:.0f} s)"
    )


def _preflight(run: TrainingRun) -> None:
    """The run's preparation step (its demos, once) and one build of its training env, before Ray
    starts, so a missing demo file or an env / penalty mismatch is a user error."""
    from bidirpen_ray.config.demos import needs_demos
    from bidirpen_ray.demos.motion_planning import DemoGenerationError

    exp = run.exp
    spinner: AbstractContextManager[object] = (
        console.status(f"preparing {exp.env.name} demos")
        if needs_demos(exp)
        else contextlib.nullcontext()
    )
    try:
        with spinner:
            run.prepare(check_env=True)
    except (ValueError, DemoGenerationError) as err:
        raise user_error(f"config error: {err}") from None
    except RuntimeError as err:
        if "Vulkan" in str(err):
            raise user_error(str(err)) from None
        raise


def _tracking(exp: ExperimentConfig) -> AbstractContextManager[RunRecorder | None]:
    """The run's MLflow recorder, or ``None`` with tracking off."""
    if not exp.tracking.enabled:
        return contextlib.nullcontext()
    from bidirpen_ray.tracking.mlflow_run import recorded_run

    return recorded_run(exp)


def _print_learning_progress(history: list[IterationReport]) -> None:
    """At most ~13 rows of the training history: every k-th iteration plus the last one."""
    if not history:
        return
    table = Table(title="Learning progress (training episodes, last 100)")
    curriculum = _POINTER_KEY in history[-1].metrics
    names = ["iteration", "env steps", "return", "success rate", "seconds"]
    if curriculum:
        names += ["mean t_i/T_i", "demos solved"]
    for name in names:
        table.add_column(name, justify="right")
    stride = max(1, len(history) // 12)
    rows = history[::stride]
    if rows[-1] is not history[-1]:
        rows.append(history[-1])
    for report in rows:
        table.add_row(
            str(report.iteration),
            f"{report.env_steps:,}",
            f"{report.episode_return_mean:.3f}",
            f"{report.success_rate:.2f}",
            f"{report.seconds:.1f}",
            *(
                [
                    f"{report.metrics.get(_POINTER_KEY, float('nan')):.3f}",
                    f"{report.metrics.get(_SOLVED_KEY, float('nan')):.2f}",
                ]
                if curriculum
                else []
            ),
        )
    stdout.print(table)
