"""`bidirpen cluster sbatch` (cluster/sbatch.py): the rendered batch script and its option checks,
and the jobs record (cluster/job_record.py)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from bidirpen_ray.cluster import job_record
from bidirpen_ray.cluster.sbatch import SbatchError, SbatchSpec, render

COMMAND = ["bidirpen", "ablate", "--config", "tune_configs/grid_maze_5x5.yaml"]


def _spec(**changes: object) -> SbatchSpec:
    fields: dict[str, object] = {
        "command": COMMAND,
        "shared": Path("/shared/me/exp"),
        "mlflow_uri": "http://mlflow.internal:5000",
    }
    fields.update(changes)
    return SbatchSpec(**fields)  # type: ignore[arg-type]


def test_script_is_valid_bash_with_every_placeholder_filled() -> None:
    script = render(_spec(nodes=3, gpus_per_node=1, partition="gpu", account="rl-lab"))
    assert "{{" not in script
    subprocess.run(["bash", "-n"], input=script, text=True, check=True)
    directives = re.findall(r"^#SBATCH (.*)$", script, flags=re.MULTILINE)
    assert "--nodes=3" in directives
    assert "--gpus-per-node=1" in directives
    assert "--partition=gpu" in directives
    assert "--account=rl-lab" in directives
    assert "--signal=B:USR1@300" in directives
    assert "--requeue" in directives
    assert "export RAY_AUTH_MODE=token" in script
    assert 'chmod 600 "$RAY_AUTH_TOKEN_PATH"' in script
    assert "BP_DASHBOARD_BIND=loopback" in script
    assert "--auto-resume" in script
    assert "bidirpen ablate --config tune_configs/grid_maze_5x5.yaml --set tune.storage_path=" in (
        script
    )


def test_optional_directives_are_left_out() -> None:
    script = render(_spec())
    assert "--partition" not in script
    assert "--account" not in script
    assert "--gpus-per-node" not in script


def test_port_ranges_of_jobs_and_nodes_do_not_overlap() -> None:
    spec = _spec()
    script = render(spec)
    base = re.search(r"BP_PORT_BASE=\$\(\( (\d+) \+ \(SLURM_JOB_ID % (\d+)\) \* (\d+) \)\)", script)
    assert base is not None
    port_min, slots, stride = (int(x) for x in base.groups())
    assert port_min + slots * stride <= 65535
    # Node i of a job uses [base + 10 + i * block, base + 10 + (i + 1) * block): inside the stride.
    block = int(re.search(r"BP_NODE_BLOCK=(\d+)", script).group(1))  # type: ignore[union-attr]
    per_host = int(re.search(r"BP_NODES_PER_HOST=(\d+)", script).group(1))  # type: ignore[union-attr]
    assert 10 + per_host * block <= stride
    assert "(index % BP_NODES_PER_HOST) * BP_NODE_BLOCK" in script


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"command": ["python", "train.py"]}, "bidirpen tune"),
        ({"command": [*COMMAND, "--resume"]}, "--auto-resume"),
        ({"shared": Path("relative/dir")}, "--shared"),
        ({"time": "two hours"}, "--time"),
        ({"partition": "gpu; rm -rf /"}, "--partition"),
        ({"bind": "loopback", "dashboard_bind": "internal"}, "--dashboard internal"),
        ({"port_min": 60000}, "--port-min"),
        ({"node_tmp": "/a/very/long/node/local/path/that/ray/sockets/hate"}, "--node-tmp"),
    ],
)
def test_bad_options_are_named(changes: dict[str, object], message: str) -> None:
    with pytest.raises(SbatchError, match=re.escape(message)):
        render(_spec(**changes))


def test_signal_lead_must_cover_the_checkpoint_grace() -> None:
    with pytest.raises(SbatchError, match="preempt_grace_s = 120"):
        render(_spec(signal_lead_s=120), grace_s=120.0)
    render(_spec(signal_lead_s=180), grace_s=120.0)


def test_cli_writes_the_script_and_rejects_a_bad_config(tmp_path: Path) -> None:
    out = tmp_path / "job.sbatch"
    base = [sys.executable, "-m", "bidirpen_ray.cli", "cluster", "sbatch"]
    common = ["--shared", str(tmp_path / "shared"), "--mlflow-uri", "http://127.0.0.1:5000"]
    proc = subprocess.run(
        [*base, *common, "--out", str(out), "--", *COMMAND],
        capture_output=True,
        text=True,
        cwd=Path(__file__).parents[2],
    )
    assert proc.returncode == 0, proc.stderr
    assert out.read_text().startswith("#!/bin/bash")
    assert out.stat().st_mode & 0o077 == 0
    bad = tmp_path / "bad.yaml"
    bad.write_text("tune: {preempt_grace_s: -1}\n")
    proc = subprocess.run(
        [*base, *common, "--", "bidirpen", "tune", "--config", str(bad)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "preempt_grace_s" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_job_record_appends_lines(tmp_path: Path) -> None:
    path = tmp_path / "jobs.jsonl"
    job_record.append(path, "start", "17", restart_count=0, git_commit="abc", outcome=None)
    job_record.append(path, "end", "17", restart_count=0, exit_status=0, outcome="completed")
    records = job_record.read(path)
    assert [r["event"] for r in records] == ["start", "end"]
    assert records[0]["git_commit"] == "abc"
    assert "outcome" not in records[0]
    assert records[1]["exit_status"] == 0
    assert path.stat().st_mode & 0o077 == 0
    assert json.loads(path.read_text().splitlines()[1])["outcome"] == "completed"
