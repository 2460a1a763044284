"""A multi-node Ray cluster on one machine, for trying cluster workflows (``bidirpen cluster``).

Nothing home-made: every node is Ray's own ``ray start --block`` process (head first, then
workers joining its GCS address), each with its own CPU count and a ``bidirpen_node_<i>`` custom
resource so work can be pinned to a node, all on 127.0.0.1 with ports of their own (the
agents' default ports would collide between nodes). Token authentication is on
(``RAY_AUTH_MODE=token``, Ray's token file ``~/.ray/auth_token``, made readable by the user
only), and the dashboard / Jobs API binds to 127.0.0.1. ``ray stop`` is not used to stop it,
because it stops *every* Ray process of the user on the machine; each node process is stopped
through its own process group instead.

State (ports, PIDs, temp dir) lives in ``<state_dir>/cluster.json``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import asdict, dataclass
from pathlib import Path

logger = logging.getLogger(__name__)

STATE_FILE = "cluster.json"
TOKEN_PATH = Path.home() / ".ray" / "auth_token"


class ClusterError(RuntimeError):
    """The local cluster could not be started, found or stopped."""


@dataclass(frozen=True)
class ClusterState:
    gcs_address: str
    dashboard_url: str
    temp_dir: str
    pids: list[int]
    cpus_per_node: int


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ensure_token() -> Path:
    """Ray's auth token exists and is readable by the user only (0600)."""
    if not TOKEN_PATH.exists():
        subprocess.run(
            [_ray_cli(), "get-auth-token", "--generate"],
            check=True,
            capture_output=True,
            env=auth_env(),
        )
    TOKEN_PATH.chmod(stat.S_IRUSR | stat.S_IWUSR)
    return TOKEN_PATH


def auth_env() -> dict[str, str]:
    """This process's environment with Ray token authentication on and this interpreter's
    ``bin`` first on PATH (so a job's ``python`` / ``bidirpen`` are this installation's)."""
    bin_dir = str(Path(sys.executable).parent)
    return {
        **os.environ,
        "RAY_AUTH_MODE": "token",
        "PATH": bin_dir + os.pathsep + os.environ.get("PATH", ""),
    }


def _ray_cli() -> str:
    exe = Path(sys.executable).with_name("ray")
    return str(exe) if exe.exists() else (shutil.which("ray") or "ray")


def _node_ports() -> list[str]:
    """Per-node ports: several nodes on one host must not share the agents' defaults (two
    dashboard agents on port 52365 leave one node without a job agent)."""
    return [
        "--node-ip-address=127.0.0.1",
        f"--dashboard-agent-listen-port={free_port()}",
        f"--dashboard-agent-grpc-port={free_port()}",
        f"--metrics-export-port={free_port()}",
        f"--runtime-env-agent-port={free_port()}",
    ]


def _start_node(args: list[str], log: Path) -> int:
    with log.open("ab") as out:
        proc = subprocess.Popen(
            [_ray_cli(), "start", "--block", *_node_ports(), *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=auth_env(),
            start_new_session=True,  # its own process group, stopped as one
        )
    return proc.pid


def _wait_for(url: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except urllib.error.HTTPError:
            return  # the server answers (401 without a token is an answer)
        except OSError:
            time.sleep(0.5)
    raise ClusterError(f"{url} did not answer within {timeout:.0f} s")


def alive_nodes(dashboard_url: str) -> int:
    """Alive nodes, from Ray's State API through the dashboard (token sent by Ray's SDK)."""
    os.environ["RAY_AUTH_MODE"] = "token"
    from ray.util.state import list_nodes

    try:
        return sum(1 for n in list_nodes(address=dashboard_url) if n.state == "ALIVE")
    except Exception:  # the head may still be starting its State API
        return 0


def node_ids(dashboard_url: str) -> dict[int, str]:
    """Alive nodes' Ray node ids by their index (the ``bidirpen_node_<i>`` resource)."""
    os.environ["RAY_AUTH_MODE"] = "token"
    from ray.util.state import list_nodes

    out = {}
    for node in list_nodes(address=dashboard_url, detail=True):
        if node.state != "ALIVE":
            continue
        for name in node.resources_total:
            if name.startswith("bidirpen_node_"):
                out[int(name.removeprefix("bidirpen_node_"))] = str(node.node_id)
    return out


def up(
    state_dir: Path, *, workers: int = 1, cpus_per_node: int = 1, timeout: float = 180
) -> ClusterState:
    """Start a head and ``workers`` worker nodes; return once all nodes are alive."""
    state_dir.mkdir(parents=True, exist_ok=True)
    if (state_dir / STATE_FILE).exists():
        raise ClusterError(
            f"a cluster is already recorded in {state_dir / STATE_FILE}; run down first"
        )
    ensure_token()
    port, dashboard_port = free_port(), free_port()
    # Short: Ray's socket paths must stay under the OS limit of ~107 characters.
    temp_dir = Path(f"/tmp/bp-{os.getuid()}-{port}")
    log = state_dir / "nodes.log"
    pids = [
        _start_node(
            [
                "--head",
                f"--port={port}",
                f"--num-cpus={cpus_per_node}",
                "--dashboard-host=127.0.0.1",
                f"--dashboard-port={dashboard_port}",
                f"--temp-dir={temp_dir}",
                '--resources={"bidirpen_node_0": 1}',
            ],
            log,
        )
    ]
    gcs = f"127.0.0.1:{port}"
    dashboard = f"http://127.0.0.1:{dashboard_port}"
    state = ClusterState(gcs, dashboard, str(temp_dir), pids, cpus_per_node)
    (state_dir / STATE_FILE).write_text(json.dumps(asdict(state), indent=2))
    try:
        _wait_for(dashboard, timeout)
        for i in range(1, workers + 1):
            pids.append(
                _start_node(
                    [
                        f"--address={gcs}",
                        f"--num-cpus={cpus_per_node}",
                        # Its own session folder: nodes sharing one would share runtime_resources,
                        # and one node's clean-up would delete a job's working_dir under another.
                        f"--temp-dir={temp_dir}-{i}",
                        f'--resources={{"bidirpen_node_{i}": 1}}',
                    ],
                    log,
                )
            )
            (state_dir / STATE_FILE).write_text(json.dumps(asdict(state), indent=2))
        deadline = time.monotonic() + timeout
        while alive_nodes(dashboard) < workers + 1:
            if time.monotonic() > deadline:
                raise ClusterError(f"only {alive_nodes(dashboard)} of {workers + 1} nodes came up")
            time.sleep(1)
    except Exception:
        down(state_dir)
        raise
    logger.info("cluster up: %s, %d nodes, dashboard %s", gcs, workers + 1, dashboard)
    return state


def read_state(state_dir: Path) -> ClusterState:
    path = state_dir / STATE_FILE
    if not path.exists():
        raise ClusterError(f"no cluster recorded in {path}; start one with `bidirpen cluster up`")
    return ClusterState(**json.loads(path.read_text()))


def down(state_dir: Path, timeout: float = 60) -> int:
    """Stop every node of the recorded cluster (workers first); returns how many were running."""
    state = read_state(state_dir)
    running = 0
    for pid in reversed(state.pids):
        try:
            os.killpg(pid, signal.SIGTERM)
            running += 1
        except ProcessLookupError:
            continue
    deadline = time.monotonic() + timeout
    for pid in state.pids:
        while time.monotonic() < deadline:
            try:
                os.killpg(pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.3)
        else:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pid, signal.SIGKILL)
    (state_dir / STATE_FILE).unlink()
    for i in range(len(state.pids)):
        shutil.rmtree(state.temp_dir if i == 0 else f"{state.temp_dir}-{i}", ignore_errors=True)
    return running
