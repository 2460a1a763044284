"""Append-only record of every Slurm job run (``<shared>/jobs.jsonl``): one JSON line when a run
starts (git commit, nodes, command, restart count) and one when it ends (exit status, outcome).

Lines are appended under an exclusive ``flock`` (the file lives on the shared file system and
runs of several jobs may end at once); an existing line is never rewritten.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
from datetime import UTC, datetime
from pathlib import Path
from typing import Any


def append(path: Path, event: str, job_id: str, **fields: Any) -> dict[str, Any]:
    """Append one record; returns it."""
    record = {
        "time": datetime.now(UTC).isoformat(timespec="seconds"),
        "event": event,
        "job_id": job_id,
        "host": socket.gethostname(),
        **{k: v for k, v in fields.items() if v is not None},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(record, sort_keys=True) + "\n"
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, line.encode())
    finally:
        os.close(fd)  # closing releases the lock
    return record


def read(path: Path) -> list[dict[str, Any]]:
    """Every record in ``path``, oldest first."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
