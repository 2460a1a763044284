"""The rendered batch script (`bidirpen cluster sbatch`) on a real Slurm: munged, slurmctld and two
slurmd started by `slurm_daemons.slurm_cluster` on this one host (two if this Slurm build allows
several slurmd per host, else one; the tests name the count). `sbatch` brings up Ray across the
allocation and runs a 2-trial tune whose results land in the shared storage path and in a real
MLflow server; USR1 to the batch shell checkpoints, requeues and resumes the same experiment.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient
from slurm_daemons import SlurmCluster, slurm_available, slurm_cluster
from support import job_runs, runs_of, tune_experiment

from bidirpen_ray.cluster import job_record

pytestmark = [
    pytest.mark.skipif(
        not slurm_available(),
        reason="slurm-wlm / munge not installed (bash scripts/setup.sh --slurm does, as root)",
    ),
    pytest.mark.skipif(os.geteuid() != 0, reason="slurmd runs as root (CI does)"),
]
logger = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parents[2]
EXPERIMENT = "bidirpen-tests"


@pytest.fixture(scope="module")
def slurm(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SlurmCluster]:
    with slurm_cluster(tmp_path_factory.mktemp("slurm"), nodes=2) as cluster:
        logger.warning(
            "Slurm test cluster: %d node(s) %s", len(cluster.node_names), cluster.node_names
        )
        yield cluster


def _render(
    tmp_path: Path, name: str, mlflow_server: str, nodes: int, env_steps: int, **extra: str
) -> tuple[Path, Path]:
    shared = tmp_path / "shared"
    config = tune_experiment(
        tmp_path / f"{name}.yaml",
        name,
        env_steps,
        checkpoint_every=1000,  # the only checkpoints are the preemption's
        preempt_grace_s=60,
    )
    script = tmp_path / f"{name}.sbatch"
    options = [f"--{k.replace('_', '-')}={v}" for k, v in extra.items()]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "bidirpen_ray.cli",
            "cluster",
            "sbatch",
            f"--nodes={nodes}",
            "--cpus-per-node=1",
            "--time=00:20:00",
            "--bind=loopback",
            f"--job-name={name}",
            f"--shared={shared}",
            f"--mlflow-uri={mlflow_server}",
            f"--setup=export PATH={Path(sys.executable).parent}:$PATH",
            f"--out={script}",
            *options,
            "--",
            "bidirpen",
            "tune",
            "--config",
            str(config),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    return script, shared


def _submit(slurm: SlurmCluster, script: Path) -> int:
    proc = slurm.run(
        ["sbatch", "--parsable", f"--partition={slurm.partition}", str(script)],
        cwd=REPO,
        check=True,
    )
    return int(proc.stdout.strip().split(";")[0])


def _job_log(shared: Path) -> str:
    return "\n".join(p.read_text() for p in sorted((shared / "logs").glob("*.out")))


def _wait_until_both_trials_run(
    slurm: SlurmCluster, job_id: int, client: MlflowClient, name: str, shared: Path
) -> None:
    """Until both trials of the job have reported two iterations to MLflow."""
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        runs = runs_of(client, EXPERIMENT, "tune", name)
        scores = [client.get_metric_history(r.info.run_id, "score") for r in runs]
        if len(runs) == 2 and all(len(s) >= 2 for s in scores):
            return
        state = slurm.job_state(job_id)
        assert state in ("PENDING", "RUNNING", "CONFIGURING"), _job_log(shared)[-4000:]
        time.sleep(1.0)
    pytest.fail("the trials did not start in time\n" + _job_log(shared)[-4000:])


def _git_commit() -> str:
    git = shutil.which("git")
    proc = subprocess.run(
        [git or "git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True
    )
    return proc.stdout.strip() if proc.returncode == 0 else "unknown"


def test_sbatch_runs_a_two_trial_tune_across_the_allocation(
    slurm: SlurmCluster, mlflow_server: str, tmp_path: Path
) -> None:
    nodes = len(slurm.node_names)
    script, shared = _render(tmp_path, "slurm-tune", mlflow_server, nodes, env_steps=2000)
    job_id = _submit(slurm, script)
    state = slurm.wait_job(job_id, timeout=600)
    log = _job_log(shared)
    assert state == "COMPLETED", log[-4000:]
    assert f"Ray cluster of {nodes} nodes" in log

    finals = [
        json.loads(p.read_text())
        for p in (shared / "ray_results" / "tune-slurm-tune" / "final_results").iterdir()
    ]
    assert len(finals) == 2
    assert all(f["trial_done"] for f in finals)
    # Two trials on `nodes` Ray nodes (2, or 1 where this Slurm runs one slurmd per host): with
    # two nodes the trials ran one per node.
    assert len({f["ray_node_id"] for f in finals}) == nodes, "the trials shared a Ray node"
    client = MlflowClient(tracking_uri=mlflow_server)
    runs = runs_of(client, EXPERIMENT, "tune", "slurm-tune")
    assert len(runs) == 2
    assert all(r.info.status == "FINISHED" for r in runs)
    assert all("evaluation/success_rate" in r.data.metrics for r in runs)

    records = [r for r in job_record.read(shared / "jobs.jsonl") if r["job_id"] == str(job_id)]
    assert [r["event"] for r in records] == ["start", "end"]
    assert records[0]["git_commit"] == _git_commit()
    assert records[1]["exit_status"] == 0
    assert records[1]["outcome"] == "completed"
    token = shared / "jobs" / str(job_id) / "ray_token"
    assert not token.exists(), "the job's token outlived the job"


def test_usr1_checkpoints_requeues_and_the_requeued_run_resumes(
    slurm: SlurmCluster, mlflow_server: str, tmp_path: Path
) -> None:
    nodes = len(slurm.node_names)
    script, shared = _render(
        tmp_path, "slurm-usr1", mlflow_server, nodes, env_steps=6000, max_restarts="1"
    )
    job_id = _submit(slurm, script)
    client = MlflowClient(tracking_uri=mlflow_server)
    _wait_until_both_trials_run(slurm, job_id, client, "slurm-usr1", shared)
    # Slurm's own delivery path of `#SBATCH --signal=B:USR1@lead`, now rather than near the limit.
    slurm.run(["scancel", "--batch", "--signal=USR1", str(job_id)], check=True)

    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        records = [r for r in job_record.read(shared / "jobs.jsonl") if r["job_id"] == str(job_id)]
        if any(r.get("outcome") == "requeued" for r in records):
            break
        time.sleep(0.5)
    else:
        pytest.fail("the job did not requeue itself\n" + _job_log(shared)[-4000:])
    slurm.wait_state(job_id, {"PENDING", "RUNNING", "COMPLETED"}, timeout=60)
    if slurm.job_state(job_id) == "PENDING":
        slurm.start_now(job_id)  # skip Slurm's requeue hold (cred_expire)
    state = slurm.wait_job(job_id, timeout=600)
    log = _job_log(shared)
    assert state == "COMPLETED", log[-4000:]
    assert "USR1 received, forwarding to the driver" in log

    records = [r for r in job_record.read(shared / "jobs.jsonl") if r["job_id"] == str(job_id)]
    assert [(r["event"], r["restart_count"], r.get("outcome")) for r in records] == [
        ("start", 0, None),
        ("end", 0, "requeued"),
        ("start", 1, None),
        ("end", 1, "completed"),
    ]
    assert records[1]["exit_status"] == 75
    experiment = shared / "ray_results" / "tune-slurm-usr1"
    trial_dirs = [p for p in experiment.iterdir() if (p / "result.json").exists()]
    assert len(trial_dirs) == 2
    for trial_dir in trial_dirs:
        results = [json.loads(x) for x in (trial_dir / "result.json").read_text().splitlines()]
        iterations = [r["trial_iteration"] for r in results]
        assert iterations.count(1) == 1, "a trial started over instead of resuming"
        assert sum(r["preemption_checkpoint"] for r in results) == 1
        assert results[-1]["trial_done"]
    runs = runs_of(client, EXPERIMENT, "tune", "slurm-usr1")
    assert len(runs) == 2, "a trial got a second MLflow run"
    assert all(r.info.status == "FINISHED" for r in runs)
    parents, _ = job_runs(client, EXPERIMENT, "tune")
    parent = next(p for p in parents if p.data.tags["bidirpen.name"] == "slurm-usr1")
    assert parent.info.status == "FINISHED"


def test_at_the_restart_cap_the_job_stops_and_a_resubmission_resumes(
    slurm: SlurmCluster, mlflow_server: str, tmp_path: Path
) -> None:
    nodes = len(slurm.node_names)
    script, shared = _render(
        tmp_path, "slurm-cap", mlflow_server, nodes, env_steps=6000, max_restarts="0"
    )
    first = _submit(slurm, script)
    client = MlflowClient(tracking_uri=mlflow_server)
    _wait_until_both_trials_run(slurm, first, client, "slurm-cap", shared)
    slurm.run(["scancel", "--batch", "--signal=USR1", str(first)], check=True)
    assert slurm.wait_job(first, timeout=300) == "FAILED", "exit 75 is not a success"
    records = [r for r in job_record.read(shared / "jobs.jsonl") if r["job_id"] == str(first)]
    assert [(r["event"], r.get("outcome")) for r in records] == [
        ("start", None),
        ("end", "stopped"),
    ]
    assert records[1]["exit_status"] == 75

    second = _submit(slurm, script)  # the user resubmits the same script
    assert slurm.wait_job(second, timeout=600) == "COMPLETED", _job_log(shared)[-4000:]
    runs = runs_of(client, EXPERIMENT, "tune", "slurm-cap")
    assert len(runs) == 2, "a trial got a second MLflow run"
    assert all(r.info.status == "FINISHED" for r in runs)
    for trial_dir in (shared / "ray_results" / "tune-slurm-cap").glob("run_trial_*"):
        results = [json.loads(x) for x in (trial_dir / "result.json").read_text().splitlines()]
        assert [r["trial_iteration"] for r in results].count(1) == 1, "a trial started over"
