"""A real two-node Ray cluster on this machine: Jobs API submission, both nodes used, token auth.

`bidirpen cluster up` starts a head and a worker as separate `ray start` processes with their own
CPUs and a `bidirpen_node_<i>` resource each; the dashboard / Jobs API listens on 127.0.0.1 only.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

NODE_PROBE = """
import ray
ray.init()

@ray.remote(num_cpus=0)
def where():
    return ray.get_runtime_context().get_node_id()

ids = [ray.get(where.options(resources={f"bidirpen_node_{i}": 0.01}).remote()) for i in (0, 1)]
print("NODE_IDS", *ids)
"""


def _bidirpen(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "bidirpen_ray.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env={**os.environ, "COLUMNS": "200"},
    )


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    root = tmp_path_factory.mktemp("cluster")
    state = root / "state"
    proc = _bidirpen("cluster", "up", "--workers", "1", "--state-dir", str(state), cwd=root)
    assert proc.returncode == 0, proc.stderr[-3000:]
    dashboard = json.loads((state / "cluster.json").read_text())["dashboard_url"]
    try:
        yield dashboard, root
    finally:
        down = _bidirpen("cluster", "down", "--state-dir", str(state), cwd=root)
        assert down.returncode == 0, down.stderr[-2000:]
        assert "2 node processes stopped" in down.stdout


def test_jobs_api_job_runs_on_both_nodes(cluster: tuple[str, Path]) -> None:
    address, root = cluster
    assert address.startswith("http://127.0.0.1:")
    work = root / "job"
    work.mkdir()
    (work / "probe.py").write_text(NODE_PROBE)
    proc = _bidirpen(
        "submit",
        "--address",
        address,
        "--working-dir",
        str(work),
        "--wait",
        "--",
        "python",
        "probe.py",
        cwd=root,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("NODE_IDS"))
    head, worker = line.split()[1:]
    assert head != worker, "the two tasks ran on the same node"
    job_id = next(x.split()[1] for x in proc.stdout.splitlines() if x.startswith("submitted"))
    listed = _bidirpen("jobs", "list", "--address", address, cwd=root)
    assert job_id in listed.stdout
    assert "SUCCEEDED" in listed.stdout
    logs = _bidirpen("jobs", "logs", "--address", address, job_id, cwd=root)
    assert "NODE_IDS" in logs.stdout


@pytest.mark.parametrize(
    ("headers", "status"),
    [({}, 401), ({"Authorization": "Bearer not-the-token"}, 403)],
    ids=["no-token", "wrong-token"],
)
def test_requests_without_the_cluster_token_are_refused(
    cluster: tuple[str, Path], headers: dict[str, str], status: int
) -> None:
    address, _ = cluster
    request = urllib.request.Request(f"{address}/api/jobs/", headers=headers)
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(request, timeout=10)
    assert err.value.code == status


def test_token_file_is_readable_by_the_user_only(cluster: tuple[str, Path]) -> None:
    token = Path.home() / ".ray" / "auth_token"
    assert token.stat().st_mode & 0o077 == 0
