"""SIGUSR1 / SIGTERM to a running `bidirpen ablate` (tune/preemption.py), against a real MLflow
server: the signal stops the job with its trials checkpointed (exit 75), the parent run is KILLED,
and `--auto-resume` continues every trial from its checkpoint to the end."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient
from support import bidirpen, finish, job_runs, runs_of, write_experiment

from bidirpen_ray.training import STATE_FILE
from bidirpen_ray.tune.preemption import PREEMPTED_EXIT

EXPERIMENT = "bidirpen-tests"


def _results(trial_dir: Path) -> list[dict[str, object]]:
    lines = (trial_dir / "result.json").read_text().splitlines()
    return [json.loads(line) for line in lines if line.strip()]


def _config(tmp_path: Path, name: str, concurrent: int) -> Path:
    return write_experiment(
        tmp_path / f"{name}.yaml",
        name,
        stop={"env_steps": 6000},  # 12 iterations of 500 steps
        # No periodic checkpoints: any checkpoint before the end is the preemption's.
        tune={"checkpoint_every": 1000, "storage_path": str(tmp_path / "ray_results")},
        ablation={
            "algorithms": ["ppo"],
            "variants": ["baseline", "penalty_bidirectional"],
            "seeds": [0],
            "max_concurrent_trials": concurrent,
        },
    )


def _args(config: Path, mlflow_server: str) -> tuple[str, ...]:
    return ("ablate", "--config", str(config), "--tracking-uri", mlflow_server, "--auto-resume")


def test_usr1_checkpoints_running_trials_and_auto_resume_continues_them(
    mlflow_server: str, tmp_path: Path
) -> None:
    name, sig = "preempt-usr1", signal.SIGUSR1
    storage = tmp_path / "ray_results"
    config = _config(tmp_path, name, concurrent=2)
    client = MlflowClient(tracking_uri=mlflow_server)
    args = _args(config, mlflow_server)
    proc = bidirpen(*args, cwd=tmp_path)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:  # both trials past their second iteration
        runs = runs_of(client, EXPERIMENT, "ablation", name)
        curves = [client.get_metric_history(r.info.run_id, "score") for r in runs]
        if len(runs) == 2 and all(len(c) >= 2 for c in curves):
            break
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        time.sleep(0.5)
    else:
        pytest.fail("the trials did not start in time")
    proc.send_signal(sig)  # the driver only, as the batch script forwards it
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == PREEMPTED_EXIT, err[-3000:]
    assert "--resume" in err
    parents, _ = job_runs(client, EXPERIMENT, "ablation")
    parent = next(p for p in parents if p.data.tags["bidirpen.name"] == name)
    assert parent.info.status == "KILLED"
    trial_dirs = sorted(p for p in (storage / f"ablation-{name}").iterdir() if p.is_dir())
    trial_dirs = [p for p in trial_dirs if (p / "result.json").exists()]
    assert len(trial_dirs) == 2
    stopped_at = {}
    for trial_dir in trial_dirs:
        results = _results(trial_dir)
        assert not any(r["trial_done"] for r in results), "a trial finished before the signal"
        # The requested checkpoint: one, on a result flagged as such, after the signal.
        checkpoints = sorted(trial_dir.glob("checkpoint_*"))
        assert len(checkpoints) == 1, checkpoints
        flagged = [r for r in results if r["preemption_checkpoint"]]
        assert len(flagged) == 1
        stopped_at[trial_dir.name] = int(flagged[0]["trial_iteration"])  # type: ignore[call-overload]

    finish(bidirpen(*args, cwd=tmp_path))

    runs = runs_of(client, EXPERIMENT, "ablation", name)
    assert len(runs) == 2, "a trial got a second MLflow run"
    for run in runs:
        assert run.info.status == "FINISHED"
        assert "evaluation/success_rate" in run.data.metrics
    parents, _ = job_runs(client, EXPERIMENT, "ablation")
    parent = next(p for p in parents if p.data.tags["bidirpen.name"] == name)
    assert parent.info.status == "FINISHED"
    for trial_dir in trial_dirs:
        iterations = [int(r["trial_iteration"]) for r in _results(trial_dir)]  # type: ignore[call-overload]
        # One run of 1..12: resumed from the requested checkpoint, neither started over nor
        # repeating iterations (Tune's record of the trial continues from that checkpoint).
        assert iterations == list(range(1, 13)), iterations
        flagged = [
            int(r["trial_iteration"])  # type: ignore[call-overload]
            for r in _results(trial_dir)
            if r["preemption_checkpoint"]
        ]
        assert flagged == [stopped_at[trial_dir.name]], "the resumed run checkpointed again"


def test_sigterm_stops_at_once_and_loses_no_finished_trial(
    mlflow_server: str, tmp_path: Path
) -> None:
    name = "preempt-term"
    config = _config(tmp_path, name, concurrent=1)
    client = MlflowClient(tracking_uri=mlflow_server)
    args = _args(config, mlflow_server)
    proc = bidirpen(*args, cwd=tmp_path)
    deadline = time.monotonic() + 300
    finished: list[str] = []
    while time.monotonic() < deadline:  # the first trial done, the second one running
        runs = runs_of(client, EXPERIMENT, "ablation", name)
        finished = [r.info.run_id for r in runs if r.info.status == "FINISHED"]
        if finished and len(runs) == 2:
            break
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        time.sleep(0.5)
    else:
        pytest.fail("no trial finished in time")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == PREEMPTED_EXIT, err[-3000:]

    finish(bidirpen(*args, cwd=tmp_path))
    runs = runs_of(client, EXPERIMENT, "ablation", name)
    assert len(runs) == 2
    assert all(r.info.status == "FINISHED" for r in runs)
    # The trial finished before SIGTERM kept its run and was not trained or evaluated again.
    assert len(client.get_metric_history(finished[0], "evaluation/success_rate")) == 1
    assert len(client.get_metric_history(finished[0], "score")) == 12


def test_corrupted_latest_checkpoint_resumes_from_the_one_before(
    mlflow_server: str, tmp_path: Path
) -> None:
    """A node dies while writing a checkpoint: `--resume` continues from the one before it."""
    name = "corrupt-checkpoint"
    storage = tmp_path / "ray_results"
    config = write_experiment(
        tmp_path / f"{name}.yaml",
        name,
        stop={"env_steps": 6000},  # 12 iterations of 500 steps
        tune={"checkpoint_every": 2, "storage_path": str(storage)},
        ablation={"algorithms": ["ppo"], "variants": ["baseline"], "seeds": [0]},
    )
    client = MlflowClient(tracking_uri=mlflow_server)
    args = _args(config, mlflow_server)
    proc = bidirpen(*args, cwd=tmp_path)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:  # past the checkpoints of iterations 2 and 4
        runs = runs_of(client, EXPERIMENT, "ablation", name)
        if runs and len(client.get_metric_history(runs[0].info.run_id, "score")) >= 5:
            break
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        time.sleep(0.5)
    else:
        pytest.fail("the trial did not get to iteration 5 in time")
    proc.send_signal(signal.SIGUSR1)  # a last checkpoint, then stop
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == PREEMPTED_EXIT, err[-3000:]
    (trial_dir,) = [
        p for p in (storage / f"ablation-{name}").iterdir() if (p / "result.json").exists()
    ]
    recorded = _results(trial_dir)
    # The checkpoint Tune resumes from is the newest one its record holds: the newest recorded
    # result that carried a checkpoint, either the signal's (flagged) or a periodic one (every 2nd
    # iteration). A periodic checkpoint that lands after the request answers it too, so the
    # flagged one need not exist (CI of stop 22). A checkpoint written after the last recorded
    # result is not in Tune's record and is not the one to corrupt (CI of the stop before).
    every = 2
    stopped_at = max(
        int(r["trial_iteration"])  # type: ignore[call-overload]
        for r in recorded
        if r["preemption_checkpoint"] or int(r["trial_iteration"]) % every == 0  # type: ignore[call-overload]
    )
    by_iteration = {
        json.loads((c / STATE_FILE).read_text())["iteration"]: c
        for c in trial_dir.glob("checkpoint_*")
    }
    assert stopped_at in by_iteration, sorted(by_iteration)
    earlier = [i for i in by_iteration if i < stopped_at]
    assert len(earlier) >= 2, sorted(by_iteration)  # iterations 2 and 4 at least
    latest, before_iteration = by_iteration[stopped_at], max(earlier)
    corrupted = 0
    for f in latest.rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])  # truncated mid-write
            corrupted += 1
    assert corrupted >= 2

    _, err = finish(bidirpen(*args, cwd=tmp_path))
    (run,) = runs_of(client, EXPERIMENT, "ablation", name)
    assert run.info.status == "FINISHED"
    assert "evaluation/success_rate" in run.data.metrics
    iterations = [int(r["trial_iteration"]) for r in _results(trial_dir)]  # type: ignore[call-overload]
    # What was recorded before the signal stays; the resumed run goes on from the checkpoint
    # before the corrupted one to the end.
    assert iterations[: len(recorded)] == list(range(1, len(recorded) + 1)), iterations
    assert iterations[len(recorded) :] == list(range(before_iteration + 1, 13)), iterations
    # Tune keeps the trial's newest `tune.checkpoints_to_keep` (default 3) checkpoints.
    kept = sorted(
        json.loads((c / STATE_FILE).read_text())["iteration"]
        for c in trial_dir.glob("checkpoint_*")
        if (c / STATE_FILE).is_file()
    )
    assert kept == [8, 10, 12], kept


def test_signal_handlers_are_the_callers_again_after_the_job(
    ray_local: None, tmp_path: Path
) -> None:
    from bidirpen_ray.config import load_config
    from bidirpen_ray.tune.runner import run_job

    config = write_experiment(
        tmp_path / "handlers.yaml",
        "handlers",
        stop={"env_steps": 500},
        tune={"storage_path": str(tmp_path / "ray_results")},
        ablation={"algorithms": ["ppo"], "variants": ["baseline"], "seeds": [0]},
        tracking={"enabled": False},
    )
    before = {s: signal.getsignal(s) for s in (signal.SIGUSR1, signal.SIGTERM)}
    result = run_job(load_config(config), "ablation")
    assert not result.interrupted
    assert [t.status for t in result.trials] == ["done"]
    # SIGTERM after the job must not be swallowed by the finished run's guard.
    assert {s: signal.getsignal(s) for s in before} == before
