"""Preemption-safe Tune jobs: SIGUSR1 (Slurm's warning before a time limit or a preemption) and
SIGTERM (the time limit itself).

Tune already ends a run gracefully on SIGINT and SIGUSR1: it leaves its loop, writes the experiment
state and returns, and ``Tuner.restore`` continues it. What it does not do is ask a *function*
trainable to checkpoint first, so every trial would lose the iterations since its last periodic
checkpoint. :class:`PreemptionGuard` adds that step and nothing else (the stop itself stays Tune's):

* **SIGUSR1** writes a request file beside the experiment folder (shared storage, so trials on
  every node see it). Each trial polls it after every iteration (:func:`checkpoint_requested`),
  reports a checkpoint once per request and then holds (:func:`hold_until_stopped`): an iteration
  trained after that checkpoint would be recorded by Tune, lost by the stop and recorded again
  after the resume. When every trial that was running has checkpointed, or ``grace_s`` has passed,
  the guard calls Tune's own handler, which stops the run.
* **SIGTERM** does not wait (Slurm sends SIGKILL ``KillWait`` seconds later): it calls Tune's
  handler at once. Finished trials lose nothing either way: each writes its final result before it
  reports (``trainable.FINAL_RESULTS_KEY``) and a restored run replays it.

The CLI exits with :data:`PREEMPTED_EXIT` when a job was stopped this way, so a batch script can
tell "stopped, resume me" from success and failure.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import time
from pathlib import Path
from types import FrameType
from typing import Any

from ray import tune

logger = logging.getLogger(__name__)

#: Exit status of a job stopped by SIGUSR1 / SIGTERM with its state saved (BSD ``EX_TEMPFAIL``).
PREEMPTED_EXIT = 75
#: Suffix of the request file, a sibling of the experiment folder (see :func:`request_path`).
REQUEST_SUFFIX = ".checkpoint_request.json"
#: Trial config key of the request file's path.
REQUEST_KEY = "checkpoint_request_file"


def request_path(experiment_dir: Path) -> Path:
    """Where the checkpoint request of the experiment at ``experiment_dir`` is written.

    Beside the experiment folder, not in it: Tune keeps a driver-side staging copy of that folder
    and syncs it over the storage copy, which would bring a deleted request back on resume.
    """
    return experiment_dir.parent / f"{experiment_dir.name}{REQUEST_SUFFIX}"


def _read_request(path: Path) -> dict[str, Any] | None:
    try:
        request = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return request if isinstance(request, dict) and "id" in request else None


def request_id(path: Path) -> str | None:
    """The id of the pending checkpoint request at ``path`` (``None`` when there is none)."""
    request = _read_request(path)
    return None if request is None else str(request["id"])


def hold_until_stopped(
    path: Path, answered_id: str, margin_s: float = 30.0, poll_s: float = 0.5
) -> float:
    """Block a trial that has answered request ``answered_id`` until the job stops it.

    Tune ends the trial's process when the guard hands over to its stop, so this normally never
    returns. It does return (and the trial trains on) if the request at ``path`` is replaced or
    withdrawn, or if the job has not stopped ``margin_s`` after the request's grace period: a stop
    that never came must not hang the trial for good. Returns the seconds held.
    """
    started = time.monotonic()
    request = _read_request(path) or {}
    limit = float(request.get("grace_s", 0.0)) + margin_s
    while request_id(path) == answered_id:
        held = time.monotonic() - started
        if held > limit:
            logger.warning(
                "checkpointed for request %s, but the job has not stopped after %.0f s; "
                "training on",
                answered_id,
                held,
            )
            break
        time.sleep(poll_s)
    return time.monotonic() - started


def checkpoint_requested(path: Path | None, answered: set[str]) -> str | None:
    """The id of a request the trial has not answered yet (it should checkpoint now), or
    ``None``. ``answered`` is the trial's own set of request ids, updated here.
    """
    if path is None:
        return None
    current = request_id(path)
    if current is None or current in answered:
        return None
    answered.add(current)
    return current


class PreemptionGuard(tune.Callback):
    """Turns SIGUSR1 into "checkpoint every running trial, then stop"; SIGTERM into "stop now".

    Installed while ``Tuner.fit`` runs: Tune registers its SIGUSR1 / SIGINT handler before it calls
    ``setup`` on its callbacks, so :meth:`setup` can keep Tune's handler and put this one in front.
    """

    def __init__(self, request_file: Path, grace_s: float) -> None:
        self.request_file = request_file
        self.grace_s = grace_s
        self.received: str | None = None
        self._tune_handler: Any = None
        self._requested_at: float | None = None
        self._waiting_for: set[str] | None = None
        self._checkpointed: set[str] = set()
        self._stopped = False

    #: The guard of the Tune run in progress (or last run) in this process. ``Tuner.restore``
    #: runs with the callbacks pickled by the first run, so the caller finds the one in use here.
    active: PreemptionGuard | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_tune_handler"] = None  # Tune's handler is a closure of one run
        return state

    def setup(self, **info: Any) -> None:
        PreemptionGuard.active = self
        self.received = None
        self._requested_at = None
        self._waiting_for = None
        self._checkpointed = set()
        self._stopped = False
        self.request_file.unlink(missing_ok=True)  # a request of an earlier, stopped run
        self._tune_handler = signal.getsignal(signal.SIGUSR1)
        signal.signal(signal.SIGUSR1, self._on_signal)
        signal.signal(signal.SIGTERM, self._on_signal)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if self.received is None:
            self.received = name
        if signum == signal.SIGTERM:
            logger.warning("SIGTERM: stopping the Tune run now (finished trials are kept)")
            self._stop()
            return
        if self._requested_at is not None:
            return
        # Set before anything slow: a second USR1 (`scancel --batch` signals the batch shell's
        # children too, and the shell forwards its own) can run this handler again mid-way.
        self._requested_at = time.monotonic()
        logger.warning(
            "SIGUSR1: asking every running trial to checkpoint, then stopping (grace %.0f s)",
            self.grace_s,
        )
        tmp = self.request_file.with_suffix(".tmp")
        tmp.parent.mkdir(parents=True, exist_ok=True)
        new_id = f"{os.getpid()}-{time.time():.6f}"
        request = {"id": new_id, "signal": name, "grace_s": self.grace_s}
        tmp.write_text(json.dumps(request))
        tmp.replace(self.request_file)

    def _stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        if callable(self._tune_handler):
            self._tune_handler(signal.SIGUSR1, None)  # Tune's graceful stop
        else:  # no Tune handler to hand over to: the default action of SIGINT
            raise KeyboardInterrupt

    def on_step_begin(self, iteration: int, trials: list[Any], **info: Any) -> None:
        if self._requested_at is None or self._stopped:
            return
        running = {t.trial_id for t in trials if t.status == "RUNNING"}
        if self._waiting_for is None:  # the trials running when the request came
            self._waiting_for = set(running)
        waiting = (self._waiting_for & running) - self._checkpointed
        waited = time.monotonic() - self._requested_at
        if not waiting:
            logger.warning("every running trial checkpointed after %.1f s; stopping", waited)
            self._stop()
        elif waited > self.grace_s:
            logger.warning(
                "grace of %.0f s over; stopping without checkpoints of %s",
                self.grace_s,
                sorted(waiting),
            )
            self._stop()

    def on_checkpoint(
        self, iteration: int, trials: list[Any], trial: Any, checkpoint: Any, **info: Any
    ) -> None:
        if self._requested_at is not None:
            self._checkpointed.add(trial.trial_id)

    @property
    def interrupted(self) -> bool:
        """Whether the run was stopped by a signal (and can be resumed)."""
        return self._stopped
