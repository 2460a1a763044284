"""Live progress in the terminal: the CLI layer's bars for ``bidirpen train`` and the Tune jobs.

Only the CLI draws on the terminal; the library below it logs. :class:`TrainProgress` follows a
:class:`~bidirpen_ray.training.TrainingRun` through its per-iteration reports;
:class:`TrialProgress` is a driver-side Tune ``Callback`` over a job's trials. The latter is
pickled with the Tuner's saved run config, so it keeps no terminal handle in its state: the rich
console and progress bar are made on first use and dropped when pickled.
"""

from __future__ import annotations

from types import TracebackType
from typing import Any

from ray import tune
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from bidirpen_ray import metrics
from bidirpen_ray.training import IterationReport
from bidirpen_ray.tune.trainable import PARAMS_KEY


class TrainProgress:
    """One bar over a training run's env steps (or its iterations, for a run that samples none:
    :func:`~bidirpen_ray.training.progress_step`), with the last return and success rate; it
    reads "evaluating" once the last iteration is in (the protocol's evaluation runs next)."""

    def __init__(self, console: Console, total: int, unit: str = "steps") -> None:
        self.total = total
        self._progress = Progress(
            TextColumn("[progress.description]{task.description}"),
            BarColumn(),
            TextColumn(f"{{task.completed:,.0f}}/{{task.total:,.0f}} {unit}"),
            TextColumn("return {task.fields[ret]}"),
            TextColumn("success {task.fields[success]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
        )
        self._task = self._progress.add_task("training", total=total, ret="-", success="-")

    def __enter__(self) -> TrainProgress:
        self._progress.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self._progress.stop()

    def update(self, report: IterationReport, step: int) -> None:
        """Show one iteration's report at ``step`` on the bar's axis."""
        self._progress.update(
            self._task,
            completed=min(step, self.total),
            ret=f"{report.episode_return_mean:.3f}",
            success=f"{report.success_rate:.2f}",
        )
        if report.last:
            self._progress.update(self._task, description="evaluating")


class TrialProgress(tune.Callback):
    """A bar over the job's trials and one line per finished trial (score, env steps)."""

    def __init__(self, total_trials: int, title: str) -> None:
        self.total = total_trials
        self.title = title
        self._progress: Any = None
        self._task: Any = None
        self._done: set[str] = set()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_progress"] = None
        state["_task"] = None
        return state

    def _bar(self) -> Any:
        if self._progress is None:
            self._progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total} trials"),
                TextColumn("{task.fields[last]}"),
                TimeElapsedColumn(),
                console=Console(stderr=True),
            )
            self._progress.start()
            self._task = self._progress.add_task(
                self.title, total=self.total, completed=len(self._done), last=""
            )
        return self._progress

    def on_trial_result(
        self, iteration: int, trials: list[Any], trial: Any, result: dict[str, Any], **info: Any
    ) -> None:
        bar = self._bar()
        running = sum(1 for t in trials if t.status == "RUNNING")
        steps = int(result.get(metrics.PROGRESS_STEP, result.get(metrics.ENV_STEPS, 0)))
        unit = result.get(metrics.PROGRESS_UNIT, "steps")
        score = float(result.get(metrics.SCORE, float("nan")))
        bar.update(
            self._task,
            last=f"{running} running · {trial}: {steps:,} {unit}, score {score:.2f}",
        )

    def on_trial_complete(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self._done.add(trial.trial_id)
        bar = self._bar()
        bar.update(self._task, completed=len(self._done))
        score = (trial.last_result or {}).get(metrics.SCORE)
        params = dict((trial.config or {}).get(PARAMS_KEY) or {})
        bar.console.print(
            f"  done {trial} {params} score {score if score is None else round(float(score), 3)}",
            highlight=False,
        )

    def on_experiment_end(self, trials: list[Any], **info: Any) -> None:
        if self._progress is not None:
            self._progress.stop()
