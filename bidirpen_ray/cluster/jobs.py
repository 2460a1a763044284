"""Ray Jobs API client for ``bidirpen submit`` / ``bidirpen jobs`` (Ray's JobSubmissionClient).

The client sends the cluster's token itself when token authentication is on (``RAY_AUTH_MODE``
set to ``token`` and Ray's token file present), so this module only shapes the request: the
entrypoint, a ``working_dir`` runtime env (the project without its venv, caches and results) and
entrypoint resources.
"""

from __future__ import annotations

import os
import shlex
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: Never uploaded with a working_dir.
WORKING_DIR_EXCLUDES = [
    ".venv",
    ".git",
    "__pycache__",
    "*.pyc",
    ".mypy_cache",
    ".ruff_cache",
    ".pytest_cache",
    ".hypothesis",
    "ray_results",
    "mlflow.db",
    "mlruns",
    "mlartifacts",
    ".bidirpen",
    "reports",
]
TERMINAL = {"SUCCEEDED", "FAILED", "STOPPED"}
#: How long a submission waits for a freshly started head's job agent.
AGENT_WAIT_S = 90.0


def client(address: str) -> Any:
    os.environ.setdefault("RAY_AUTH_MODE", "token")
    from ray.job_submission import JobSubmissionClient

    return JobSubmissionClient(address)


def submit(
    address: str,
    command: Sequence[str],
    *,
    working_dir: Path | None,
    num_cpus: float | None = None,
    env_vars: dict[str, str] | None = None,
) -> str:
    """Submit ``command`` as a Ray job; returns the job id."""
    runtime_env: dict[str, Any] = {}
    if working_dir is not None:
        runtime_env["working_dir"] = str(working_dir)
        runtime_env["excludes"] = WORKING_DIR_EXCLUDES
    if env_vars:
        runtime_env["env_vars"] = dict(env_vars)
    c = client(address)
    deadline = time.monotonic() + AGENT_WAIT_S
    while True:
        try:
            return str(
                c.submit_job(
                    entrypoint=shlex.join(command),
                    runtime_env=runtime_env or None,
                    entrypoint_num_cpus=num_cpus,
                )
            )
        except RuntimeError as err:
            # A head that has just started answers 500 until its job agent registers.
            if "No available agent" not in str(err) or time.monotonic() > deadline:
                raise
            time.sleep(1.0)


def wait(address: str, job_id: str, timeout: float) -> str:
    """Poll until the job ends (or ``timeout``); returns its final status."""
    c = client(address)
    deadline = time.monotonic() + timeout
    status = str(c.get_job_status(job_id))
    while status not in TERMINAL and time.monotonic() < deadline:
        time.sleep(1.0)
        status = str(c.get_job_status(job_id))
    return status


def list_jobs(address: str) -> list[dict[str, Any]]:
    return [
        {
            "job_id": j.submission_id or j.job_id,
            "status": str(j.status),
            "entrypoint": j.entrypoint,
            "start_time": j.start_time,
        }
        for j in client(address).list_jobs()
    ]


def logs(address: str, job_id: str) -> str:
    return str(client(address).get_job_logs(job_id))


def stop(address: str, job_id: str) -> bool:
    return bool(client(address).stop_job(job_id))
