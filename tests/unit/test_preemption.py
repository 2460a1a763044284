"""PreemptionGuard (tune/preemption.py): SIGUSR1 asks running trials to checkpoint, then hands over
to Tune's stop; SIGTERM hands over at once. Real signals to this process; trials are plain
records with the two fields the guard reads."""

from __future__ import annotations

import json
import logging
import os
import pickle
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from bidirpen_ray.tune.preemption import (
    PreemptionGuard,
    checkpoint_requested,
    hold_until_stopped,
    request_id,
)


@dataclass
class TrialRecord:
    trial_id: str
    status: str


@pytest.fixture
def tune_stops() -> Iterator[list[int]]:
    """Stands in for the handler Tune installs during fit (it records the stops asked for)."""
    calls: list[int] = []
    previous = {s: signal.getsignal(s) for s in (signal.SIGUSR1, signal.SIGTERM)}
    signal.signal(signal.SIGUSR1, lambda signum, frame: calls.append(signum))
    try:
        yield calls
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _guard(tmp_path: Path, grace_s: float = 60.0) -> PreemptionGuard:
    guard = PreemptionGuard(tmp_path / "exp" / "checkpoint_request.json", grace_s)
    guard.setup()
    return guard


def test_usr1_waits_for_every_running_trial_to_checkpoint(
    tmp_path: Path, tune_stops: list[int]
) -> None:
    guard = _guard(tmp_path)
    trials: list[Any] = [TrialRecord("a", "RUNNING"), TrialRecord("b", "RUNNING")]
    trials.append(TrialRecord("c", "PENDING"))
    os.kill(os.getpid(), signal.SIGUSR1)
    assert request_id(guard.request_file) is not None
    guard.on_step_begin(1, trials)
    assert not tune_stops
    assert not guard.interrupted
    guard.on_checkpoint(1, trials, trials[0], checkpoint=None)
    guard.on_step_begin(2, trials)
    assert not tune_stops, "trial b has not checkpointed yet"
    guard.on_checkpoint(2, trials, trials[1], checkpoint=None)
    guard.on_step_begin(3, trials)
    assert tune_stops == [signal.SIGUSR1]
    assert guard.interrupted
    assert guard.received == "SIGUSR1"
    guard.on_step_begin(4, trials)
    assert len(tune_stops) == 1, "Tune's stop is asked for once"


def test_a_trial_that_ends_meanwhile_is_not_waited_for(
    tmp_path: Path, tune_stops: list[int]
) -> None:
    guard = _guard(tmp_path)
    trials: list[Any] = [TrialRecord("a", "RUNNING"), TrialRecord("b", "RUNNING")]
    os.kill(os.getpid(), signal.SIGUSR1)
    guard.on_step_begin(1, trials)
    trials[1].status = "TERMINATED"
    guard.on_checkpoint(1, trials, trials[0], checkpoint=None)
    guard.on_step_begin(2, trials)
    assert tune_stops == [signal.SIGUSR1]


def test_usr1_stops_after_the_grace_period_without_checkpoints(
    tmp_path: Path, tune_stops: list[int]
) -> None:
    guard = _guard(tmp_path, grace_s=0.01)
    trials: list[Any] = [TrialRecord("a", "RUNNING")]
    os.kill(os.getpid(), signal.SIGUSR1)
    guard.on_step_begin(1, trials)
    assert not tune_stops

    time.sleep(0.05)
    guard.on_step_begin(2, trials)
    assert tune_stops == [signal.SIGUSR1]


def test_sigterm_stops_at_once(tmp_path: Path, tune_stops: list[int]) -> None:
    guard = _guard(tmp_path)
    os.kill(os.getpid(), signal.SIGTERM)
    assert tune_stops == [signal.SIGUSR1]
    assert guard.interrupted
    assert guard.received == "SIGTERM"
    assert request_id(guard.request_file) is None, "no checkpoint request on SIGTERM"


def test_setup_clears_a_stale_request(tmp_path: Path, tune_stops: list[int]) -> None:
    request = tmp_path / "exp" / "checkpoint_request.json"
    request.parent.mkdir()
    request.write_text('{"id": "old", "signal": "SIGUSR1"}')
    guard = PreemptionGuard(request, 60.0)
    guard.setup()
    assert not request.exists()
    assert PreemptionGuard.active is guard


def test_trial_answers_each_request_once(tmp_path: Path) -> None:
    request = tmp_path / "checkpoint_request.json"
    answered: set[str] = set()
    assert checkpoint_requested(None, answered) is None
    assert checkpoint_requested(request, answered) is None
    request.write_text('{"id": "1", "signal": "SIGUSR1"}')
    assert checkpoint_requested(request, answered) == "1"
    assert checkpoint_requested(request, answered) is None, "answered already"
    request.write_text('{"id": "2", "signal": "SIGUSR1"}')
    assert checkpoint_requested(request, answered) == "2"
    request.write_text("not json")
    assert checkpoint_requested(request, answered) is None
    request.write_text('["a list, not a request"]')
    assert checkpoint_requested(request, answered) is None


def test_guard_pickles_without_tunes_handler(tmp_path: Path, tune_stops: list[int]) -> None:

    guard = _guard(tmp_path)
    copy = pickle.loads(pickle.dumps(guard))
    assert copy.request_file == guard.request_file
    assert copy._tune_handler is None


def test_a_second_usr1_during_the_first_makes_no_second_request(
    tmp_path: Path, tune_stops: list[int]
) -> None:
    guard = _guard(tmp_path)
    seen: list[str | None] = []

    class Reentrant(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if not seen:
                seen.append(None)
                os.kill(os.getpid(), signal.SIGUSR1)  # arrives while the first is handled
            seen.append(request_id(guard.request_file))

    handler = Reentrant()
    logging.getLogger("bidirpen_ray.tune.preemption").addHandler(handler)
    try:
        os.kill(os.getpid(), signal.SIGUSR1)
    finally:
        logging.getLogger("bidirpen_ray.tune.preemption").removeHandler(handler)
    final = request_id(guard.request_file)
    assert final is not None
    # A trial polling meanwhile would have seen one request id only.
    assert all(x in (None, final) for x in seen), seen


def test_a_trial_that_checkpointed_holds_while_its_request_stands(tmp_path: Path) -> None:
    request = tmp_path / "checkpoint_request.json"
    request.write_text('{"id": "1", "signal": "SIGUSR1", "grace_s": 60}')
    timer = threading.Timer(0.6, lambda: request.write_text('{"id": "2", "signal": "SIGUSR1"}'))
    timer.start()
    try:
        held = hold_until_stopped(request, "1", poll_s=0.05)
    finally:
        timer.cancel()
    assert held >= 0.5, "it trained on while the request it answered was pending"
    assert held < 30, "a replaced request releases it"


def test_a_held_trial_trains_on_when_no_stop_comes(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    request = tmp_path / "checkpoint_request.json"
    request.write_text('{"id": "1", "signal": "SIGUSR1", "grace_s": 0.2}')
    with caplog.at_level(logging.WARNING, logger="bidirpen_ray.tune.preemption"):
        held = hold_until_stopped(request, "1", margin_s=0.2, poll_s=0.05)
    assert 0.4 <= held < 30
    assert "has not stopped" in caplog.text
    assert hold_until_stopped(tmp_path / "none.json", "1") < 1, "no request: no hold"


def test_the_request_carries_the_grace_period(tmp_path: Path, tune_stops: list[int]) -> None:
    guard = _guard(tmp_path, grace_s=42.0)
    os.kill(os.getpid(), signal.SIGUSR1)
    assert json.loads(guard.request_file.read_text())["grace_s"] == 42.0
