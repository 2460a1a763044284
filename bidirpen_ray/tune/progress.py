"""Live progress of a Tune job in the terminal (a Tune ``Callback``, driver side).

It is pickled with the Tuner's saved run config, so it keeps no terminal handle in its state:
the rich console and progress bar are made on first use and dropped when pickled.
"""

from __future__ import annotations

from typing import Any

from ray import tune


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
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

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
        bar.update(
            self._task,
            last=f"{running} running · {trial}: {int(result.get('env_steps', 0)):,} steps, "
            f"score {float(result.get('score', float('nan'))):.2f}",
        )

    def on_trial_complete(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self._done.add(trial.trial_id)
        bar = self._bar()
        bar.update(self._task, completed=len(self._done))
        score = (trial.last_result or {}).get("score")
        bar.console.print(
            f"  done {trial} {dict((trial.config or {}).get('params') or {})} "
            f"score {score if score is None else round(float(score), 3)}",
            highlight=False,
        )

    def on_experiment_end(self, trials: list[Any], **info: Any) -> None:
        if self._progress is not None:
            self._progress.stop()
