"""`bidirpen tune` / `ablate` / `report` against a real MLflow server on 127.0.0.1 (#5).

Every job runs as its own `bidirpen` process (as a user runs it), with its own local Ray.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient

from bidirpen_ray.config import load_config
from bidirpen_ray.tracking.tune_runs import TAG_JOB, TAG_TRIAL_ID
from bidirpen_ray.tune.trainable import FAIL_ONCE_ENV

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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real `mlflow server` bound to 127.0.0.1 with a sqlite store and served artifacts."""
    root = tmp_path_factory.mktemp("mlflow-server")
    port = _free_port()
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
            proc.kill()
            raise RuntimeError("mlflow server did not come up")
        time.sleep(0.5)
    try:
        yield uri
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)


def _write_config(path: Path, name: str, **sections: object) -> Path:
    data = {**TINY, "name": name, **sections}
    path.write_text(yaml.safe_dump(data))
    return path


def _bidirpen(*args: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "bidirpen_ray.cli", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "200", **(env or {})},
        start_new_session=True,
    )


def _finish(proc: subprocess.Popen[str], timeout: float = 600) -> tuple[str, str]:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-4000:]
    return out, err


def _children(client: MlflowClient, experiment: str, job: str) -> tuple[list, list]:  # type: ignore[type-arg]
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return [], []
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    parents = [r for r in runs if TAG_JOB in r.data.tags and TAG_TRIAL_ID not in r.data.tags]
    parents = [r for r in parents if r.data.tags[TAG_JOB] == job]
    children = [r for r in runs if TAG_TRIAL_ID in r.data.tags and r.data.tags[TAG_JOB] == job]
    return parents, children


def test_two_trial_tune_is_recorded_in_the_server(mlflow_server: str, tmp_path: Path) -> None:
    config = _write_config(
        tmp_path / "tune.yaml",
        "tune-two",
        stop={"env_steps": 1500},
        tune={
            "num_samples": 2,
            "max_concurrent_trials": 2,
            "scheduler": "fifo",
            "checkpoint_every": 2,
            "storage_path": str(tmp_path / "ray_results"),
            "search_space": {
                "penalty.rho": {"type": "loguniform", "low": 0.001, "high": 0.05},
                "curriculum.forward_fraction": {"type": "uniform", "low": 0.3, "high": 0.9},
            },
        },
        penalty={"enabled": True},
        curriculum={"bidirectional": True},
    )
    best = tmp_path / "best.yaml"
    out, _ = _finish(
        _bidirpen(
            "tune",
            "--config",
            str(config),
            "--tracking-uri",
            mlflow_server,
            "--best-out",
            str(best),
            cwd=tmp_path,
        )
    )
    assert "best weights" in out

    client = MlflowClient(tracking_uri=mlflow_server)
    parents, children = _children(client, "bidirpen-tests", "tune")
    assert len(parents) == 1
    parent = parents[0]
    assert parent.info.status == "FINISHED"
    assert parent.data.tags["git_commit"]
    assert parent.data.tags["optuna_version"]
    assert len(children) == 2
    sampled = set()
    for child in children:
        assert child.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert child.info.status == "FINISHED"
        assert child.data.params["env.name"] == "GridMaze-5x5-v0"
        rho = float(child.data.params["penalty.rho"])
        assert 0.001 <= rho <= 0.05
        assert child.data.params["sampled.penalty.rho"] == child.data.params["penalty.rho"]
        sampled.add(rho)
        assert 0.0 <= child.data.metrics["evaluation/success_rate"] <= 1.0
        curve = client.get_metric_history(child.info.run_id, "env_runners/success_rate")
        assert len(curve) >= 2
        assert [a.path for a in client.list_artifacts(child.info.run_id)] == ["config.yaml"]
    assert len(sampled) == 2
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} >= {
        "best.yaml",
        "config.yaml",
    }
    best_exp = load_config(best)
    assert best_exp.penalty.rho in sampled


def _ablation_config(tmp_path: Path, name: str, steps: int) -> Path:
    return _write_config(
        tmp_path / f"{name}.yaml",
        name,
        stop={"env_steps": steps},
        tune={"checkpoint_every": 1, "storage_path": str(tmp_path / "ray_results")},
        ablation={
            "algorithms": ["ppo"],
            "variants": ["baseline", "penalty_bidirectional"],
            "seeds": [0, 1],
            "max_concurrent_trials": 1,
        },
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["sigint", "sigkill"])
def test_killed_ablation_resumes_without_losing_or_duplicating_trials(
    mlflow_server: str, tmp_path: Path, sig: signal.Signals
) -> None:
    name = f"resume-{sig.name.lower()}"
    config = _ablation_config(tmp_path, name, steps=3000)
    client = MlflowClient(tracking_uri=mlflow_server)
    proc = _bidirpen(
        "ablate", "--config", str(config), "--tracking-uri", mlflow_server, cwd=tmp_path
    )
    deadline = time.monotonic() + 400
    finished_before: dict[str, str] = {}
    while time.monotonic() < deadline:
        _, children = _children(client, "bidirpen-tests", "ablation")
        mine = [c for c in children if c.data.tags["trial_name"].startswith("run_trial")]
        mine = [c for c in mine if name in _parent_name(client, c)]
        done = [c for c in mine if c.info.status == "FINISHED"]
        if done and len(mine) >= 2:
            finished_before = {c.data.tags[TAG_TRIAL_ID]: c.info.run_id for c in done}
            break
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        time.sleep(1.0)
    assert finished_before, "no trial finished in time"
    os.killpg(proc.pid, sig)
    proc.wait(timeout=120)
    if sig == signal.SIGKILL:
        # The killed driver's Ray processes went with its process group.
        time.sleep(2)

    out, _ = _finish(
        _bidirpen(
            "ablate",
            "--config",
            str(config),
            "--tracking-uri",
            mlflow_server,
            "--resume",
            cwd=tmp_path,
        )
    )
    assert "Table I" in out

    _, children = _children(client, "bidirpen-tests", "ablation")
    mine = [c for c in children if name in _parent_name(client, c)]
    trial_ids = [c.data.tags[TAG_TRIAL_ID] for c in mine]
    assert len(trial_ids) == 4, trial_ids  # 1 algorithm x 2 variants x 2 seeds
    assert len(set(trial_ids)) == 4, "a trial got a second MLflow run"
    for child in mine:
        assert child.info.status == "FINISHED"
        assert "evaluation/success_rate" in child.data.metrics
    for trial_id, run_id in finished_before.items():
        # The finished trial kept its run and was not evaluated again.
        evaluations = client.get_metric_history(run_id, "evaluation/success_rate")
        assert len(evaluations) == 1, (trial_id, evaluations)


def _parent_name(client: MlflowClient, child: object) -> str:
    parent_id = child.data.tags["mlflow.parentRunId"]  # type: ignore[attr-defined]
    return str(client.get_run(parent_id).data.tags.get("bidirpen.name", ""))


def test_failing_trial_is_retried_and_report_regenerates(
    mlflow_server: str, tmp_path: Path
) -> None:
    name = "retry"
    config = _write_config(
        tmp_path / "retry.yaml",
        name,
        stop={"env_steps": 1000},
        tune={"max_failures": 1, "storage_path": str(tmp_path / "ray_results")},
        ablation={"algorithms": ["ppo"], "variants": ["baseline"], "seeds": [0]},
    )
    markers = tmp_path / "failed-once"
    _finish(
        _bidirpen(
            "ablate",
            "--config",
            str(config),
            "--tracking-uri",
            mlflow_server,
            cwd=tmp_path,
            env={FAIL_ONCE_ENV: str(markers)},
        )
    )
    assert len(list(markers.iterdir())) == 1, "the trial failed once"
    client = MlflowClient(tracking_uri=mlflow_server)
    _, children = _children(client, "bidirpen-tests", "ablation")
    mine = [c for c in children if _parent_name(client, c) == name]
    assert len(mine) == 1
    assert mine[0].info.status == "FINISHED"
    assert "evaluation/success_rate" in mine[0].data.metrics

    # `bidirpen report` in a new process, from MLflow alone.
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "bidirpen_ray.cli",
            "report",
            "--experiment",
            name,
            "--tracking-uri",
            mlflow_server,
            "--mlflow-experiment",
            "bidirpen-tests",
            "--out",
            str(tmp_path / "report"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Table I" in proc.stdout
    assert (tmp_path / "report" / "table_i.md").read_text().count("| PPO |") == 1
    assert (tmp_path / "report" / "heatmap_ppo.png").stat().st_size > 1000
    parents, _ = _children(client, "bidirpen-tests", "ablation")
    parent = next(p for p in parents if p.data.tags["bidirpen.name"] == name)
    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id, "report")}
    assert "report/table_i.md" in artifacts
    assert "report/summary.md" in artifacts
