"""`bidirpen tune` / `ablate` / `report` against a real MLflow server on 127.0.0.1.

Every job runs as its own `bidirpen` process (as a user runs it), with its own local Ray.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from grid_evaluation import assert_grid_evaluation_metrics
from mlflow.tracking import MlflowClient
from support import (
    TINY,
    bidirpen,
    finish,
    job_runs,
    mlflow_server,
    parent_name,
    runs_of,
    tune_experiment,
    write_experiment,
)

from bidirpen_ray.config import load_config
from bidirpen_ray.tracking.tune_runs import TAG_TRIAL_ID
from bidirpen_ray.tune.trainable import FAIL_ONCE_ENV

EXPERIMENT = "bidirpen-tests"


def test_two_trial_tune_is_recorded_in_the_server(mlflow_server: str, tmp_path: Path) -> None:
    config = write_experiment(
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
    out, _ = finish(
        bidirpen(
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
    parents, children = job_runs(client, "bidirpen-tests", "tune")
    parents = [p for p in parents if p.data.tags["bidirpen.name"] == "tune-two"]
    children = [c for c in children if parent_name(client, c) == "tune-two"]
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
        assert_grid_evaluation_metrics(child.data.metrics, episodes=TINY["evaluation"]["episodes"])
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
    return write_experiment(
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
    proc = bidirpen(
        "ablate", "--config", str(config), "--tracking-uri", mlflow_server, cwd=tmp_path
    )
    deadline = time.monotonic() + 400
    finished_before: dict[str, str] = {}
    while time.monotonic() < deadline:
        _, children = job_runs(client, "bidirpen-tests", "ablation")
        mine = [c for c in children if c.data.tags["trial_name"].startswith("run_trial")]
        mine = [c for c in mine if name in parent_name(client, c)]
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

    out, _ = finish(
        bidirpen(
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

    _, children = job_runs(client, "bidirpen-tests", "ablation")
    mine = [c for c in children if name in parent_name(client, c)]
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


def test_failing_trial_is_retried_and_report_regenerates(
    mlflow_server: str, tmp_path: Path
) -> None:
    name = "retry"
    config = write_experiment(
        tmp_path / "retry.yaml",
        name,
        stop={"env_steps": 1000},
        tune={"max_failures": 1, "storage_path": str(tmp_path / "ray_results")},
        ablation={"algorithms": ["ppo"], "variants": ["baseline"], "seeds": [0]},
    )
    markers = tmp_path / "failed-once"
    finish(
        bidirpen(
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
    # A resume from another folder with the default (relative) store would write the job's
    # records elsewhere: refused before Ray starts, naming the store to pass; nothing created.
    other = tmp_path / "other"
    other.mkdir()
    refused = bidirpen("ablate", "--config", str(config), "--resume", cwd=other)
    _, err = refused.communicate(timeout=120)
    assert refused.returncode == 2, err[-3000:]
    assert f"--tracking-uri {mlflow_server}" in err
    assert "Traceback" not in err
    assert not (other / "mlflow.db").exists()
    client = MlflowClient(tracking_uri=mlflow_server)
    _, children = job_runs(client, "bidirpen-tests", "ablation")
    mine = [c for c in children if parent_name(client, c) == name]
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
    parents, _ = job_runs(client, "bidirpen-tests", "ablation")
    parent = next(p for p in parents if p.data.tags["bidirpen.name"] == name)
    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id, "report")}
    assert "report/table_i.md" in artifacts
    assert "report/summary.md" in artifacts


def test_a_finished_ablation_is_continued_to_a_larger_budget(
    mlflow_server: str, tmp_path: Path
) -> None:
    """`ablate --continue-from`: Tune never reruns a finished trial, so a longer budget is a new
    job whose trial starts from the finished one's last checkpoint (env steps, iteration and
    training seconds carry on) and says so in MLflow; a mismatched config is refused first."""
    ablation = {"algorithms": ["ppo"], "variants": ["baseline"], "seeds": [0]}
    storage = tmp_path / "ray_results"
    short = write_experiment(
        tmp_path / "short.yaml",
        "cont-short",
        stop={"env_steps": 1000},
        tune={"storage_path": str(storage)},
        ablation=ablation,
    )
    finish(
        bidirpen("ablate", "--config", str(short), "--tracking-uri", mlflow_server, cwd=tmp_path)
    )
    source = storage / "ablation-cont-short"
    last = max((source).glob("run_trial_*/checkpoint_*"))

    def longer(*overrides: str) -> subprocess.Popen[str]:
        return bidirpen(
            "ablate",
            "--config",
            str(short),
            "--set",
            "name=cont-long",
            "--set",
            "stop.env_steps=2000",
            *(a for o in overrides for a in ("--set", o)),
            "--tracking-uri",
            mlflow_server,
            "--continue-from",
            str(source),
            cwd=tmp_path,
        )

    refused = longer("penalty.rho=0.5")
    _, err = refused.communicate(timeout=120)
    assert refused.returncode == 2, err[-3000:]
    assert "penalty.rho (was" in err
    assert "Traceback" not in err
    assert not (storage / "ablation-cont-long").exists(), "refused before the job started"

    finish(longer())
    client = MlflowClient(tracking_uri=mlflow_server)
    _, children = job_runs(client, EXPERIMENT, "ablation")
    mine = [c for c in children if parent_name(client, c) == "cont-long"]
    assert len(mine) == 1
    child = mine[0]
    assert child.info.status == "FINISHED"
    assert child.data.tags["continued_from"] == str(last)
    steps = [m.step for m in client.get_metric_history(child.info.run_id, "score")]
    assert steps
    assert min(steps) > 1000, steps  # it went on from the short job's 1000 steps
    assert max(steps) >= 2000
    assert "evaluation/success_rate" in child.data.metrics


def test_mlflow_server_stopped_and_restarted_mid_job_loses_no_record(tmp_path: Path) -> None:
    """The tracking server goes away while both trials run and comes back on the same port: the
    driver keeps the trials' records (tracking/tune_runs.py: buffer, retry), the job ends 0, and
    every iteration's metric point and the final evaluation are in MLflow."""
    name = "mlflow-outage"
    config = tune_experiment(tmp_path / "outage.yaml", name, 6000)  # 12 iterations per trial
    root = tmp_path / "server"
    root.mkdir()
    with contextlib.ExitStack() as first:
        uri = first.enter_context(mlflow_server(root))
        client = MlflowClient(tracking_uri=uri)
        proc = bidirpen("tune", "--config", str(config), "--tracking-uri", uri, cwd=tmp_path)
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:  # both trials past their second iteration
            runs = runs_of(client, EXPERIMENT, "tune", name)
            if len(runs) == 2 and all(
                len(client.get_metric_history(r.info.run_id, "score")) >= 2 for r in runs
            ):
                break
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            time.sleep(0.5)
        else:
            pytest.fail("the trials did not start in time")
    # Stopped: the trials go on reporting for a while.
    time.sleep(15)
    assert proc.poll() is None, "the job ended while the server was away"
    port = int(uri.rsplit(":", 1)[1])
    with mlflow_server(root, port=port):
        finish(proc)
        runs = runs_of(client, EXPERIMENT, "tune", name)
        assert len(runs) == 2, "a trial got a second run"
        for run in runs:
            assert run.info.status == "FINISHED"
            assert "evaluation/success_rate" in run.data.metrics
            steps = [m.step for m in client.get_metric_history(run.info.run_id, "score")]
            # One point per iteration (env steps ~500 apart), none lost in the outage.
            assert len(set(steps)) == 12, sorted(steps)
            assert max(steps) >= 6000, sorted(steps)


def test_trials_read_the_demo_file_a_relative_path_names_in_the_drivers_folder(
    ray_local: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Tune runs a trial in a working folder of its own: a relative ``env.demos`` (or the
    default ``env.demo_dir``) must still name the driver's file, not one the trial cannot find
    (or generates again)."""
    from bidirpen_ray.runtime.demos import prepare_demos
    from bidirpen_ray.tune.runner import run_job

    monkeypatch.chdir(tmp_path)
    sections = {
        "stop": {"env_steps": 500},
        "tune": {"storage_path": str(tmp_path / "ray_results")},
        "ablation": {"algorithms": ["ppo"], "variants": ["bidirectional"], "seeds": [0]},
        "tracking": {"enabled": False},
    }
    bidirectional = write_experiment(
        tmp_path / "a.yaml", "a", curriculum={"bidirectional": True}, **sections
    )
    made = prepare_demos(load_config(bidirectional))  # the demo file, then moved
    assert made is not None
    for suffix in (".h5", ".json"):  # a demo is an .h5 + .json pair
        made.with_suffix(suffix).rename((tmp_path / "my_demos").with_suffix(suffix))
    exp = load_config(
        write_experiment(
            tmp_path / "b.yaml",
            "relative-demos",
            env={**TINY["env"], "demos": "my_demos.h5"},  # type: ignore[dict-item]
            **sections,
        )
    )
    result = run_job(exp, "ablation")
    assert [t.status for t in result.trials] == ["done"], result.trials
