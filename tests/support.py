"""Helpers shared by the integration and cluster tiers: `bidirpen` subprocesses, a real MLflow
server on 127.0.0.1 and queries of the runs a job recorded there.

(`tests/` is on sys.path because pytest inserts the directory of `tests/conftest.py`.)
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import yaml
from mlflow.tracking import MlflowClient

from bidirpen_ray.cluster.local import free_port
from bidirpen_ray.tracking.tune_runs import TAG_JOB, TAG_TRIAL_ID

#: A small GridMaze experiment: a few seconds per trial on one CPU.
TINY = {
    "env": {"name": "GridMaze-5x5-v0", "num_envs_per_env_runner": 2},
    "algorithm": {
        "train_batch_size": 500,
        "minibatch_size": 250,
        "num_epochs": 2,
        "hidden_sizes": [32, 32],
    },
    "evaluation": {"episodes": 10},
    "tracking": {"experiment_name": "bidirpen-tests"},
}


def write_experiment(path: Path, name: str, **sections: object) -> Path:
    """Write the TINY experiment called `name`, with `sections` replacing its own, to `path`."""
    data = {**TINY, "name": name, **sections}
    path.write_text(yaml.safe_dump(data))
    return path


def tune_experiment(path: Path, name: str, env_steps: int, **tune: object) -> Path:
    """A 2-trial penalty-weight search (FIFO, both trials at once) of the TINY experiment."""
    return write_experiment(
        path,
        name,
        stop={"env_steps": env_steps},
        tune={
            "num_samples": 2,
            "max_concurrent_trials": 2,
            "scheduler": "fifo",
            "search_space": {"penalty.rho": {"type": "loguniform", "low": 0.001, "high": 0.05}},
            **tune,
        },
        penalty={"enabled": True},
    )


def bidirpen(*args: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    """`python -m bidirpen_ray.cli ARGS` in its own process group, output captured."""
    return subprocess.Popen(
        [sys.executable, "-m", "bidirpen_ray.cli", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "200", **(env or {})},
        start_new_session=True,
    )


def finish(proc: subprocess.Popen[str], timeout: float = 600) -> tuple[str, str]:
    """Wait for a `bidirpen` process; it must exit 0."""
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-4000:]
    return out, err


@contextlib.contextmanager
def mlflow_server(root: Path, port: int | None = None) -> Iterator[str]:
    """A real `mlflow server` bound to 127.0.0.1 with a sqlite store and served artifacts (on
    ``port``, e.g. to restart one, else a free one)."""
    port = port or free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mlflow",
            "server",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--backend-store-uri",
            f"sqlite:///{root / 'mlflow.db'}",
            "--artifacts-destination",
            str(root / "artifacts"),
            "--workers",
            "1",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        # MLflow's job runners (8 background processes the tests never use) took the server's
        # start past 90 s and its stop past 30 s on a loaded 2-core host; 17 s / 2 s without.
        env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
    )
    uri = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while True:
        try:
            with urllib.request.urlopen(f"{uri}/health", timeout=2) as response:
                if response.status == 200:
                    break
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            # The whole session: `mlflow server` starts uvicorn and job runners that outlive it.
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
            raise RuntimeError("mlflow server did not come up")
        time.sleep(0.5)
    try:
        yield uri
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)


def job_runs(client: MlflowClient, experiment: str, job: str) -> tuple[list[Any], list[Any]]:
    """(parent runs, trial runs) of every `job` ("tune" / "ablation") in an MLflow experiment."""
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return [], []
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    parents = [r for r in runs if TAG_JOB in r.data.tags and TAG_TRIAL_ID not in r.data.tags]
    parents = [r for r in parents if r.data.tags[TAG_JOB] == job]
    children = [r for r in runs if TAG_TRIAL_ID in r.data.tags and r.data.tags[TAG_JOB] == job]
    return parents, children


def parent_name(client: MlflowClient, child: Any) -> str:
    """The `bidirpen.name` (experiment name) of a trial run's parent."""
    parent_id = child.data.tags["mlflow.parentRunId"]
    return str(client.get_run(parent_id).data.tags.get("bidirpen.name", ""))


def runs_of(client: MlflowClient, experiment: str, job: str, name: str) -> list[Any]:
    """The trial runs of the job called `name`."""
    _, children = job_runs(client, experiment, job)
    return [c for c in children if parent_name(client, c) == name]


def success_over_seeds(
    config: Path | None,
    overrides: list[str],
    *,
    algorithm: str,
    variants: list[str],
    seeds: list[int],
    storage: Path,
) -> dict[str, dict[int, float]]:
    """Final evaluation success (the protocol's episodes) per variant and seed of one algorithm.

    Runs variants x seeds as one ablation job (`bidirpen ablate`'s path: Tune, two trials at a
    time on the two CPUs), without MLflow. A learning test asserts on these rates over several
    seeds, never on one: RL on CPU diverges between processor kinds.
    """
    from bidirpen_ray import metrics
    from bidirpen_ray.config import load_config
    from bidirpen_ray.tune.runner import run_job

    exp = load_config(
        config,
        [
            *overrides,
            "tracking.enabled=false",
            f"tune.storage_path={storage}",
            f"ablation.algorithms=[{algorithm}]",
            f"ablation.variants={list(variants)}",
            f"ablation.seeds={list(seeds)}",
            "ablation.max_concurrent_trials=2",
        ],
    )
    result = run_job(exp, "ablation")
    rates: dict[str, dict[int, float]] = {variant: {} for variant in variants}
    for trial in result.trials:
        assert trial.status == "done", trial
        assert trial.evaluated, trial
        assert trial.last[metrics.EVAL_EPISODES] == exp.evaluation.episodes, trial.last
        assert trial.score is not None, trial
        rates[str(trial.params["variant"])][int(trial.params["seed"])] = float(trial.score)
    for variant, by_seed in rates.items():
        assert sorted(by_seed) == sorted(seeds), (variant, by_seed)
    return rates


_TRAIN_RESULT = re.compile(
    r"success rate ([0-9.]+) over (\d+) evaluation episodes, mean return (-?[0-9.]+)"
)


class TrainResult(NamedTuple):
    """A `bidirpen train` run's final evaluation: success rate and mean (raw) return."""

    success: float
    return_mean: float


def train_success_over_seeds(
    config: Path,
    overrides: Sequence[str],
    *,
    seeds: Sequence[int],
    episodes: int,
    root: Path,
    timeout: float,
    args: Sequence[str] = (),
) -> dict[int, TrainResult]:
    """Final evaluation per seed of `bidirpen train --config CONFIG ARGS --no-tracking`,
    every seed at once in a folder of its own under ``root``, one torch thread each.

    For learning tests whose budget is env steps or gradient steps, not time: a run's result
    does not depend on how fast it went, so three one-thread runs keep both cores busy to the
    end. Each run must exit 0 and report ``episodes`` evaluation episodes.
    """
    procs = {}
    for seed in seeds:
        run_dir = root / f"seed{seed}"
        run_dir.mkdir(parents=True)
        sets = [arg for item in overrides for arg in ("--set", item)]
        # Output to files, not pipes: a pipe nobody reads yet fills and stalls its run.
        with (run_dir / "out.log").open("w") as out, (run_dir / "err.log").open("w") as err:
            procs[seed] = subprocess.Popen(
                [
                    sys.executable, "-m", "bidirpen_ray.cli", "train", "--config", str(config),
                    *args, "--seed", str(seed), "--no-tracking", *sets,
                ],
                cwd=run_dir,
                stdout=out,
                stderr=err,
                text=True,
                env={**os.environ, "COLUMNS": "200", "OMP_NUM_THREADS": "1"},
                start_new_session=True,  # its Ray processes go with it on a kill below
            )  # fmt: skip
    deadline = time.monotonic() + timeout
    try:
        for proc in procs.values():
            proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:  # a run past the deadline (or an interrupted test) leaves none behind
        for proc in procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    results: dict[int, TrainResult] = {}
    for seed, proc in procs.items():
        out_text = (root / f"seed{seed}" / "out.log").read_text()
        err_text = (root / f"seed{seed}" / "err.log").read_text()
        assert proc.returncode == 0, (seed, err_text[-3000:])
        match = _TRAIN_RESULT.search(out_text)
        assert match is not None, (seed, out_text[-3000:], err_text[-3000:])
        assert int(match.group(2)) == episodes, (seed, match.group(0))
        results[seed] = TrainResult(float(match.group(1)), float(match.group(3)))
    return results


#: What :func:`seeded_run` returns: env steps after each iteration, and the learned weights.
RunRecord = tuple[list[int], dict[str, Any]]


def seeded_run(exp: Any) -> RunRecord:
    """One training run of ``exp`` (an ``ExperimentConfig``): env steps after each iteration, and
    the default module's learned weights as arrays -- what two runs of one seed must share."""
    import numpy as np
    from ray.rllib.core import DEFAULT_MODULE_ID

    from bidirpen_ray.training import TrainingRun

    with TrainingRun(exp) as run:
        steps = [report.env_steps for report in run.iterations()]
        weights = run.algorithm.learner_group.get_weights()[DEFAULT_MODULE_ID]
    return steps, {key: np.asarray(value) for key, value in weights.items()}


def assert_same_run(first: RunRecord, second: RunRecord) -> None:
    """Two :func:`seeded_run` results are identical: iterations and every weight."""
    import numpy as np

    assert second[0] == first[0]
    assert second[1].keys() == first[1].keys()
    for key, value in first[1].items():
        np.testing.assert_array_equal(second[1][key], value, err_msg=key)
