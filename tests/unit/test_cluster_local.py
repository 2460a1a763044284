"""`bidirpen cluster up` (cluster/local.py) without Ray: its ports, and what it does when a node's
`ray start` exits before the node joins. A stand-in `ray start` plays each node from a plan."""

from __future__ import annotations

import json
import os
import random
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest

from bidirpen_ray.cluster import local

FAKE_RAY = """#!{python}
import json, os, signal, sys, time
from pathlib import Path

args = dict(a[2:].split("=", 1) for a in sys.argv[1:] if a.startswith("--") and "=" in a)
index = int(next(iter(json.loads(args["resources"]))).removeprefix("bidirpen_node_"))
plan_dir = Path(os.environ["FAKE_RAY_DIR"])
counter = plan_dir / f"starts-{{index}}"
start = int(counter.read_text()) + 1 if counter.exists() else 1
counter.write_text(str(start))
(plan_dir / f"args-{{index}}-{{start}}.json").write_text(json.dumps(args))
session = Path(args["temp-dir"]) / "session_fake"
(session / "logs").mkdir(parents=True)
(Path(args["temp-dir"]) / "session_latest").symlink_to(session)
plan = json.loads((plan_dir / "plan.json").read_text()).get(str(index), [])
action = plan[start - 1] if start <= len(plan) else "join"
if action == "exit":
    failed = f"Check failed: fake agent of node {{index}} published no port"
    (session / "logs" / "raylet.out").write_text(f"INFO starting\\n{{failed}}\\nINFO bye\\n")
    print(f"fake ray start: node {{index}} start {{start}} gives up", flush=True)
    sys.exit(1)
signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
if action == "join":
    (plan_dir / f"alive-{{index}}").write_text(str(os.getpid()))
while True:
    time.sleep(1)
"""


def _running(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _alive(plan_dir: Path) -> set[int]:
    """The indices of the stand-in nodes that joined and still run."""
    out = set()
    for marker in plan_dir.glob("alive-*"):
        if _running(int(marker.read_text())):
            out.add(int(marker.name.removeprefix("alive-")))
    return out


@pytest.fixture
def fake_ray(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """The plan folder: write ``plan.json`` ({index: [action per start]}, actions ``exit``,
    ``join`` (the default) or ``hang``); the stand-in records each start's options there."""
    plan_dir = tmp_path / "plan"
    plan_dir.mkdir()
    (plan_dir / "plan.json").write_text("{}")
    script = tmp_path / "ray"
    script.write_text(FAKE_RAY.format(python=sys.executable))
    script.chmod(0o755)
    monkeypatch.setenv("FAKE_RAY_DIR", str(plan_dir))
    monkeypatch.setattr(local, "_ray_cli", lambda: str(script))
    monkeypatch.setattr(local, "ensure_token", lambda: local.TOKEN_PATH)
    monkeypatch.setattr(local, "alive_indices", lambda url: (_alive(plan_dir), ""))
    monkeypatch.setattr(local, "POLL_S", 0.05)
    yield plan_dir
    for marker in plan_dir.glob("alive-*"):  # a failed test must not leave stand-ins running
        pid = int(marker.read_text())
        if _running(pid):
            os.killpg(pid, 9)


def _start_args(plan_dir: Path, index: int, start: int) -> dict[str, str]:
    return dict(json.loads((plan_dir / f"args-{index}-{start}.json").read_text()))


def _ports(args: dict[str, str]) -> set[int]:
    return {int(v) for k, v in args.items() if k.endswith("port")}


@pytest.mark.parametrize("failing", [0, 1], ids=["head", "worker"])
def test_a_node_whose_start_exits_is_started_again_on_fresh_ports(
    fake_ray: Path, tmp_path: Path, failing: int
) -> None:
    (fake_ray / "plan.json").write_text(json.dumps({str(failing): ["exit"]}))
    state_dir = tmp_path / "state"
    state = local.up(state_dir, workers=1, timeout=30)

    assert (fake_ray / f"starts-{failing}").read_text() == "2"
    assert (fake_ray / f"starts-{1 - failing}").read_text() == "1"
    first, second = _start_args(fake_ray, failing, 1), _start_args(fake_ray, failing, 2)
    assert not _ports(first) & _ports(second), "the second start reused a port of the first"
    # The recorded PIDs are the live nodes' (the second start's for the failed node).
    live = [int((fake_ray / f"alive-{i}").read_text()) for i in (0, 1)]
    assert state.pids == live
    assert local.read_state(state_dir).pids == live
    assert state.gcs_address == f"127.0.0.1:{_start_args(fake_ray, 0, 1 + (failing == 0))['port']}"
    kept = state_dir / local.FAILED_NODES_DIR / f"node-{failing}-try-1" / "raylet.out"
    assert "Check failed: fake agent" in kept.read_text()
    assert f"=== node {failing}, attempt 2:" in (state_dir / local.NODES_LOG).read_text()

    assert local.down(state_dir, timeout=10) == 2
    assert not any(_running(pid) for pid in live)
    assert not Path(state.temp_dir).exists()
    assert not Path(f"{state.temp_dir}-1").exists()


def test_a_node_that_fails_twice_ends_up_with_its_logs_in_the_error(
    fake_ray: Path, tmp_path: Path
) -> None:
    (fake_ray / "plan.json").write_text(json.dumps({"1": ["exit", "exit"]}))
    state_dir = tmp_path / "state"
    with pytest.raises(local.ClusterError) as err:
        local.up(state_dir, workers=1, timeout=30)
    message = str(err.value)
    assert "node 1 (a worker) did not come up on any of its 2 starts" in message
    assert "exited with code 1" in message
    assert str(state_dir / local.FAILED_NODES_DIR / "node-1-try-2") in message
    assert "raylet.out: Check failed: fake agent of node 1 published no port" in message
    assert f"Last {local.LOG_TAIL_LINES} lines of {state_dir / local.NODES_LOG}" in message
    assert "fake ray start: node 1 start 2 gives up" in message  # from the nodes.log tail
    # Nothing is left running or recorded.
    assert not (state_dir / local.STATE_FILE).exists()
    assert not _running(int((fake_ray / "alive-0").read_text()))


def test_a_node_that_runs_but_never_joins_is_not_restarted(fake_ray: Path, tmp_path: Path) -> None:
    (fake_ray / "plan.json").write_text(json.dumps({"1": ["hang"]}))
    state_dir = tmp_path / "state"
    with pytest.raises(local.ClusterError, match=r"did not join within 1 s") as err:
        local.up(state_dir, workers=1, timeout=1)
    assert "on any of its" not in str(err.value)
    assert (fake_ray / "starts-1").read_text() == "1"
    assert not (state_dir / local.STATE_FILE).exists()


def test_the_log_tail_drops_colour_codes_and_keeps_the_last_lines(tmp_path: Path) -> None:
    log = tmp_path / "nodes.log"
    log.write_text("".join(f"\x1b[32mline {i}\x1b[39m\n" for i in range(50)))
    tail = local.log_tail(log, lines=3).splitlines()
    assert tail == ["  line 47", "  line 48", "  line 49"]


@pytest.fixture
def linux_ephemeral(monkeypatch: pytest.MonkeyPatch) -> tuple[int, int]:
    monkeypatch.setattr(local, "ephemeral_port_range", lambda: (32768, 60999))
    return 32768, 60999


def test_ports_are_distinct_and_outside_the_ephemeral_range(
    linux_ephemeral: tuple[int, int],
) -> None:
    low, high = linux_ephemeral
    picker = local.PortPicker(random.Random(3))
    nodes = [local.node_ports(picker, head=True, cpus=2)]
    nodes += [local.node_ports(picker, head=False, cpus=8) for _ in range(3)]
    assert {"port", "dashboard-port", "node-manager-port", "runtime-env-agent-port"} <= set(
        nodes[0]
    )
    assert "port" not in nodes[1]
    singles = [p for ports in nodes for k, p in ports.items() if "worker-port" not in k]
    ranges = [range(n["min-worker-port"], n["max-worker-port"] + 1) for n in nodes]
    assert [len(r) for r in ranges] == [local.MIN_WORKER_PORTS] + [
        8 * local.WORKER_PORTS_PER_CPU
    ] * 3
    every = singles + [p for r in ranges for p in r]
    assert len(every) == len(set(every)), "a port was drawn twice"
    assert all(local.PORT_FLOOR <= p <= 65535 and not low <= p <= high for p in every)


def test_a_port_in_use_is_not_drawn(linux_ephemeral: tuple[int, int]) -> None:
    free = next(p for p in range(local.PORT_FLOOR, 65536) if local.port_is_free(p))
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        busy = held.getsockname()[1]
        assert not local.port_is_free(busy)
        picker = local.PortPicker(random.Random(0))
        picker.pool = [busy] * 50 + [free]  # nearly every draw hits the busy port
        assert picker.port() == free
    assert local.port_is_free(busy)
