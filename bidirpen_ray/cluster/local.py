"""A multi-node Ray cluster on one machine, for trying cluster workflows (``bidirpen cluster``).

Nothing home-made: every node is Ray's own ``ray start --block`` process (the head first, then
the workers joining its GCS address one at a time), each with its own CPU count and a
``bidirpen_node_<i>`` custom resource so work can be pinned to a node. Token authentication is on
(``RAY_AUTH_MODE=token``, Ray's token file ``~/.ray/auth_token``, made readable by the user
only), and the dashboard / Jobs API binds to 127.0.0.1. ``ray stop`` is not used to stop it,
because it stops *every* Ray process of the user on the machine; each node process is stopped
through its own process group instead.

**Ports.** Several clusters may share the host (a test module's and a test's own, or a user's),
so every port ``ray start`` lets us set is explicit and distinct: the GCS, dashboard and Ray
Client server ports of the head, and on every node the node manager, object manager, dashboard
agent (HTTP and gRPC), metrics export and runtime-env agent ports and a worker port range of its
own (Ray's defaults, 10001 for the client server and 10002-19999 for workers, would be shared by
every cluster on the host). They are drawn at random from outside the kernel's ephemeral range,
where no other process's ``connect()`` or ``bind(0)`` can take a port between our pick and Ray's
bind, and are checked free when drawn.

**Start-up failures.** A node's ``ray start`` gives up by itself when one of its parts is slow:
the raylet aborts when the dashboard agent has not published its port within about 15 s, and
``ray start`` exits when its raylet has not registered with the GCS within 30 s (both are fixed
in Ray; a host whose cores are busy, such as two clusters on 2 cores, misses them now and then).
``up`` watches each node's process while it waits for the node to join and starts a node whose
process exited once more, on fresh ports. A node that fails twice, or never joins, ends ``up``
with an error that carries the last lines of ``<state_dir>/nodes.log`` and the path of a copy of
the node's Ray session logs under ``<state_dir>/failed-nodes/`` (the copy outlives ``down``).

State (ports, PIDs, temp dir) lives in ``<state_dir>/cluster.json``.
"""

from __future__ import annotations

import contextlib
import errno
import importlib.util
import json
import logging
import os
import random
import re
import shlex
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

logger = logging.getLogger(__name__)

STATE_FILE = "cluster.json"
NODES_LOG = "nodes.log"
FAILED_NODES_DIR = "failed-nodes"
TOKEN_PATH = Path.home() / ".ray" / "auth_token"

START_ATTEMPTS = 2
"""A node whose ``ray start`` exits before the node joins is started this many times in all."""
LOG_TAIL_LINES = 30
PORT_FLOOR = 20000
"""Ports are drawn from ``PORT_FLOOR``-65535: below it lie Ray's own defaults (6379, 8265, 10001,
10002-19999 for workers) and the usual services."""
MIN_WORKER_PORTS = 200
WORKER_PORTS_PER_CPU = 32
POLL_S = 1.0

_LINUX_EPHEMERAL = (32768, 60999)
_MIN_POOL = 2000
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_RAY_BOILERPLATE = re.compile(
    r"An unexpected system state has occurred\..*?work with you to fix it\.\s*"
)
_ERROR_LINE = re.compile(r"Check failed|Timed out|timed out|^\w*(Error|Exception)\b|\bFATAL\b")


class ClusterError(RuntimeError):
    """The local cluster could not be started, found or stopped."""


@dataclass(frozen=True)
class ClusterState:
    gcs_address: str
    dashboard_url: str
    temp_dir: str
    pids: list[int]
    cpus_per_node: int
    ports: list[dict[str, int]] = field(default_factory=list)
    """Per node index: ``ray start`` port option (without ``--``) -> port."""


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (from the kernel's ephemeral range)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ephemeral_port_range() -> tuple[int, int]:
    """The kernel's range for ``connect()`` source ports and ``bind(0)`` (inclusive)."""
    try:
        low, high = (
            int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        )
    except (OSError, ValueError):
        return _LINUX_EPHEMERAL
    return low, high


def port_is_free(port: int) -> bool:
    """Nothing is bound to TCP ``port`` on any IPv4 (or IPv6, where there is IPv6) address."""
    families = [(socket.AF_INET, "")] + ([(socket.AF_INET6, "::")] if socket.has_ipv6 else [])
    for family, host in families:
        try:
            with socket.socket(family, socket.SOCK_STREAM) as s:
                s.bind((host, port))
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                return False
            # No such address family here (an IPv4-only container): nothing to collide with.
    return True


class PortPicker:
    """Distinct TCP ports for one cluster, free when drawn and outside the ephemeral range.

    Where the ephemeral range leaves fewer than 2000 ports above ``PORT_FLOOR`` (a host that
    widened it), ports come from all of ``PORT_FLOOR``-65535 instead.
    """

    def __init__(self, rng: random.Random | None = None) -> None:
        low, high = ephemeral_port_range()
        outside = [p for p in range(PORT_FLOOR, 65536) if not low <= p <= high]
        self.pool = outside if len(outside) >= _MIN_POOL else list(range(PORT_FLOOR, 65536))
        self._in_pool = set(self.pool)
        self.taken: set[int] = set()
        self._rng = rng or random.Random()

    def port(self) -> int:
        for _ in range(1000):
            port = self._rng.choice(self.pool)
            if port not in self.taken and port_is_free(port):
                self.taken.add(port)
                return port
        raise ClusterError(f"no free TCP port found in {PORT_FLOOR}-65535 after 1000 draws")

    def block(self, size: int) -> tuple[int, int]:
        """``size`` consecutive free ports: (first, last)."""
        for _ in range(200):
            first = self._rng.choice(self.pool)
            ports = range(first, first + size)
            if all(p in self._in_pool and p not in self.taken for p in ports) and all(
                port_is_free(p) for p in ports
            ):
                self.taken.update(ports)
                return first, first + size - 1
        raise ClusterError(f"no {size} consecutive free TCP ports found in {PORT_FLOOR}-65535")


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
        # No Prometheus endpoint: Ray's metrics exporter listens on every interface and answers
        # without the token; nothing here reads it (docs/usage/cluster.md,
        # "Ports: every listener, its bind address and who may connect").
        "RAY_enable_metrics_collection": "0",
        "PATH": bin_dir + os.pathsep + os.environ.get("PATH", ""),
    }


def _ray_cli() -> str:
    exe = Path(sys.executable).with_name("ray")
    return str(exe) if exe.exists() else (shutil.which("ray") or "ray")


def node_ports(picker: PortPicker, *, head: bool, cpus: int) -> dict[str, int]:
    """Every port ``ray start`` takes for one node, by option name (without ``--``)."""
    names = ["port", "dashboard-port"] if head else []
    if head and importlib.util.find_spec("grpc") is not None:
        # Ray starts its client server (default port 10001) on every head that has grpc; the
        # option is refused where it has not.
        names.append("ray-client-server-port")
    names += [
        "node-manager-port",
        "object-manager-port",
        "dashboard-agent-listen-port",
        "dashboard-agent-grpc-port",
        "runtime-env-agent-port",
    ]
    ports = {name: picker.port() for name in names}
    first, last = picker.block(max(MIN_WORKER_PORTS, WORKER_PORTS_PER_CPU * cpus))
    ports["min-worker-port"], ports["max-worker-port"] = first, last
    return ports


@dataclass
class _Node:
    index: int
    attempt: int
    proc: subprocess.Popen[bytes]
    temp_dir: Path
    ports: dict[str, int]
    started: float


def _start_node(
    index: int,
    attempt: int,
    *,
    head_node: _Node | None,
    picker: PortPicker,
    cpus: int,
    log: Path,
) -> _Node:
    """Launch node ``index`` (0: the head) on fresh ports; its output is appended to ``log``."""
    ports = node_ports(picker, head=head_node is None, cpus=cpus)
    if head_node is None:
        # Short: Ray's socket paths must stay under the OS limit of ~107 characters.
        temp_dir = Path(f"/tmp/bp-{os.getuid()}-{ports['port']}")
        role = ["--head", "--dashboard-host=127.0.0.1"]
    else:
        # Its own session folder: nodes sharing one would share runtime_resources, and one
        # node's clean-up would delete a job's working_dir under another.
        temp_dir = Path(f"{head_node.temp_dir}-{index}")
        role = [f"--address={_gcs_address(head_node)}"]
    command = [
        _ray_cli(),
        "start",
        "--block",
        *role,
        "--node-ip-address=127.0.0.1",
        f"--num-cpus={cpus}",
        f"--temp-dir={temp_dir}",
        f'--resources={{"bidirpen_node_{index}": 1}}',
        *(f"--{name}={port}" for name, port in ports.items()),
        "--disable-usage-stats",
        "--log-color=false",
    ]
    env = {
        **auth_env(),
        **(_no_metric_servers(ports["port"]) if head_node is None else {}),
        # No drain on SIGTERM: it only helps Serve, and with the GCS stopped in the same
        # process group it waits its full 30 s for nothing on every `down`.
        "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0",
    }
    with log.open("ab") as out:
        out.write(f"=== node {index}, attempt {attempt}: {shlex.join(command[1:])}\n".encode())
        out.flush()
        proc = subprocess.Popen(
            command,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,  # its own process group, stopped as one
        )
    return _Node(index, attempt, proc, temp_dir, ports, time.monotonic())


def _no_metric_servers(gcs_port: int) -> dict[str, str]:
    """The head's autoscaler and dashboard start Prometheus servers on fixed ports (44217,
    44227) on all interfaces, answering without the token, with no switch to turn them off;
    each is skipped when its port cannot be bound, so both are pointed at the GCS's own port
    (docs/usage/cluster.md, "Ports: every listener, its bind address and who may connect")."""
    return {"AUTOSCALER_METRIC_PORT": str(gcs_port), "DASHBOARD_METRIC_PORT": str(gcs_port)}


def _gcs_address(head: _Node) -> str:
    return f"127.0.0.1:{head.ports['port']}"


def _dashboard_url(head: _Node) -> str:
    return f"http://127.0.0.1:{head.ports['dashboard-port']}"


def node_ids(dashboard_url: str) -> dict[int, str]:
    """Alive nodes' Ray node ids by their index (the ``bidirpen_node_<i>`` resource)."""
    os.environ["RAY_AUTH_MODE"] = "token"
    from ray.util.state import list_nodes

    out = {}
    for node in list_nodes(address=dashboard_url, detail=True, timeout=10):
        if node.state != "ALIVE":
            continue
        for name in node.resources_total:
            if name.startswith("bidirpen_node_"):
                out[int(name.removeprefix("bidirpen_node_"))] = str(node.node_id)
    return out


def alive_indices(dashboard_url: str) -> tuple[set[int], str]:
    """The indices of the alive nodes, and why the State API did not answer ("" if it did)."""
    try:
        return set(node_ids(dashboard_url)), ""
    except Exception as err:  # the head may still be starting its dashboard / State API
        return set(), f"{type(err).__name__}: {err}"


def _join(node: _Node, dashboard_url: str, timeout: float) -> str | None:
    """Wait until ``node`` is alive in the cluster: None, or why it did not join."""
    deadline = node.started + timeout
    while True:
        code = node.proc.poll()
        if code is not None:
            took = time.monotonic() - node.started
            return (
                f"its `ray start` (pid {node.proc.pid}) exited with code {code} after {took:.0f} s"
            )
        alive, error = alive_indices(dashboard_url)
        if node.index in alive and node.proc.poll() is None:
            return None
        if time.monotonic() > deadline:
            why = f"; the State API said {error}" if error else ""
            return f"it did not join within {timeout:.0f} s (its `ray start` is running{why})"
        time.sleep(POLL_S)


def _session_logs(temp_dir: Path) -> Path | None:
    """The ``logs`` folder of the node's latest Ray session under ``temp_dir``, if any."""
    latest = temp_dir / "session_latest"
    if latest.exists():
        return latest.resolve() / "logs"
    sessions = sorted(temp_dir.glob("session_*/logs"), key=lambda p: p.stat().st_mtime)
    return sessions[-1] if sessions else None


def _keep_logs(node: _Node, state_dir: Path) -> tuple[str, Path | None]:
    """Copy the node's Ray session logs to ``<state_dir>/failed-nodes/``: where they are (in
    words) and the copy's folder."""
    source = _session_logs(node.temp_dir)
    if source is None or not source.is_dir():
        return f"none: {node.temp_dir} holds no Ray session folder", None
    target = state_dir / FAILED_NODES_DIR / f"node-{node.index}-try-{node.attempt}"
    with contextlib.suppress(shutil.Error, OSError):  # files may vanish while copied
        shutil.copytree(
            source,
            target,
            symlinks=True,
            ignore=shutil.ignore_patterns("sockets", "*.sock"),
            dirs_exist_ok=True,
        )
    return f"{target} (a copy of {source})", target


def _clean(line: str) -> str:
    """``line`` without terminal colour codes and Ray's "you have likely discovered a bug"."""
    return _RAY_BOILERPLATE.sub("", _ANSI.sub("", line))


def error_lines(logs: Path, per_file: int = 2, limit: int = 12) -> list[str]:
    """The last error lines (a failed check, a traceback's last line, a timeout) of each Ray
    log under ``logs``, as ``file: line``."""
    found: list[str] = []
    for path in sorted(p for p in logs.rglob("*") if p.suffix in (".out", ".err", ".log")):
        with contextlib.suppress(OSError):
            rows = path.read_text(errors="replace").splitlines()
            hits = [_clean(r).strip() for r in rows if _ERROR_LINE.search(r)]
            found += [f"{path.relative_to(logs)}: {hit[:400]}" for hit in hits[-per_file:]]
    return found[-limit:]


def _group_running(pgid: int) -> bool:
    """Some process of process group ``pgid`` is still running (zombies do not count: a
    container whose init does not reap them would keep them for ever)."""
    with contextlib.suppress(ChildProcessError):
        os.waitpid(pgid, os.WNOHANG)  # reap the leader if it is our child (`up` failing)
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    import psutil

    for proc in psutil.process_iter(["status"]):
        with contextlib.suppress(psutil.Error, OSError):
            if proc.info["status"] != psutil.STATUS_ZOMBIE and os.getpgid(proc.pid) == pgid:
                return True
    return False


def _stop_group(pid: int, timeout: float = 10) -> None:
    """SIGKILL the process group of ``pid`` and wait until it is gone."""
    deadline = time.monotonic() + timeout
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pid, signal.SIGKILL)
    while _group_running(pid) and time.monotonic() < deadline:
        time.sleep(0.1)


def _discard(node: _Node) -> None:
    """Stop what is left of a failed node and remove its session folder."""
    _stop_group(node.proc.pid)
    node.proc.wait()
    shutil.rmtree(node.temp_dir, ignore_errors=True)


def log_tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    """The last ``lines`` lines of ``path``, without terminal colour codes, indented."""
    try:
        text = path.read_bytes()[-64_000:].decode("utf-8", "replace")
    except OSError as err:
        return f"  ({path} could not be read: {err})"
    return "\n".join("  " + _clean(row)[:400] for row in text.splitlines()[-lines:])


def _record(state_dir: Path, nodes: list[_Node], cpus_per_node: int) -> ClusterState:
    head = nodes[0]
    state = ClusterState(
        gcs_address=_gcs_address(head),
        dashboard_url=_dashboard_url(head),
        temp_dir=str(head.temp_dir),
        pids=[node.proc.pid for node in nodes],
        cpus_per_node=cpus_per_node,
        ports=[node.ports for node in nodes],
    )
    (state_dir / STATE_FILE).write_text(json.dumps(asdict(state), indent=2))
    return state


def up(
    state_dir: Path, *, workers: int = 1, cpus_per_node: int = 1, timeout: float = 180
) -> ClusterState:
    """Start a head and ``workers`` worker nodes, one at a time; return once all are alive.

    ``timeout``: seconds each node's start may take to join. A node whose ``ray start`` exits
    first is started once more on fresh ports (``START_ATTEMPTS``).
    """
    if state_dir.exists() and not state_dir.is_dir():
        raise ClusterError(f"--state-dir {state_dir} is a file; name a folder (it is created)")
    state_dir.mkdir(parents=True, exist_ok=True)
    if (state_dir / STATE_FILE).exists():
        raise ClusterError(
            f"a cluster is already recorded in {state_dir / STATE_FILE}; run down first"
        )
    ensure_token()
    picker = PortPicker()
    log = state_dir / NODES_LOG
    nodes: list[_Node] = []
    try:
        for index in range(workers + 1):
            for attempt in range(1, START_ATTEMPTS + 1):
                head = nodes[0] if index > 0 else None
                node = _start_node(
                    index, attempt, head_node=head, picker=picker, cpus=cpus_per_node, log=log
                )
                nodes[index:] = [node]
                _record(state_dir, nodes, cpus_per_node)
                failure = _join(node, _dashboard_url(nodes[0]), timeout)
                if failure is None:
                    break
                exited = node.proc.poll() is not None
                # Stopped before its logs are copied: Ray's log monitor moves a dead process's
                # logs into logs/old/ while the copy runs.
                _stop_group(node.proc.pid)
                kept, copy = _keep_logs(node, state_dir)
                if not exited or attempt == START_ATTEMPTS:
                    role = "the head" if index == 0 else "a worker"
                    tries = "" if attempt == 1 else f" on any of its {attempt} starts"
                    errors = "".join(f"\n  {line}" for line in error_lines(copy)) if copy else ""
                    raise ClusterError(
                        f"node {index} ({role}) did not come up{tries}: {failure}.\n"
                        f"Its Ray session logs: {kept}; their error lines:{errors or ' none'}\n"
                        f"Last {LOG_TAIL_LINES} lines of {log}:\n{log_tail(log)}"
                    )
                logger.warning(
                    "node %d: %s; its Ray session logs: %s; starting it again on fresh ports",
                    index,
                    failure,
                    kept,
                )
                _discard(node)
        state = _record(state_dir, nodes, cpus_per_node)
    except BaseException:
        if (state_dir / STATE_FILE).exists():
            down(state_dir)
        raise
    logger.info(
        "cluster up: %s, %d nodes, dashboard %s",
        state.gcs_address,
        workers + 1,
        state.dashboard_url,
    )
    return state


def read_state(state_dir: Path) -> ClusterState:
    path = state_dir / STATE_FILE
    if not path.exists():
        raise ClusterError(f"no cluster recorded in {path}; start one with `bidirpen cluster up`")
    try:
        return ClusterState(**json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError, UnicodeDecodeError) as err:
        raise ClusterError(
            f"{path} is not a cluster record written by `bidirpen cluster up` ({err}); stop its "
            "Ray processes with `ray stop` and remove the file"
        ) from None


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
        while _group_running(pid):
            if time.monotonic() > deadline:
                _stop_group(pid)
                break
            time.sleep(0.3)
    (state_dir / STATE_FILE).unlink()
    for i in range(len(state.pids)):
        shutil.rmtree(state.temp_dir if i == 0 else f"{state.temp_dir}-{i}", ignore_errors=True)
    return running
