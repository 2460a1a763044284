"""A real two-node Ray cluster on this machine: Jobs API submission, both nodes used, token auth.

`bidirpen cluster up` starts a head and a worker as separate `ray start` processes with their own
CPUs and a `bidirpen_node_<i>` resource each; the dashboard / Jobs API listens on 127.0.0.1 only.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from grid_evaluation import assert_grid_evaluation_metrics
from mlflow.tracking import MlflowClient
from support import TINY, runs_of, tune_experiment, write_experiment

from bidirpen_ray.config import VARIANTS
from bidirpen_ray.metrics import ENV_RUNNER_NODES, LEARNER_NODES
from bidirpen_ray.tracking.tune_runs import TAG_TRIAL_ID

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


def _cluster_up(state: Path, *options: str) -> dict[str, object]:
    """`bidirpen cluster up --workers 1 OPTIONS`; its recorded state. On a failure the message
    has the CLI's error: the node that failed, its kept Ray logs and the tail of nodes.log."""
    proc = _bidirpen(
        "cluster", "up", "--workers", "1", *options, "--state-dir", str(state), cwd=state.parent,
        timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-12000:]
    return dict(json.loads((state / "cluster.json").read_text()))


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    root = tmp_path_factory.mktemp("cluster")
    state = root / "state"
    dashboard = str(_cluster_up(state)["dashboard_url"])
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


def _job_status(address: str, job_id: str, timeout: float, root: Path) -> str:
    """`bidirpen jobs wait` (a client process of its own, as a user runs it)."""
    # The client process gets the wait's own timeout and a margin, not _bidirpen's 300 s
    # default (the 24-trial job took 290 s alone and longer beside other load).
    proc = _bidirpen(
        "jobs",
        "wait",
        "--address",
        address,
        "--timeout",
        str(timeout),
        job_id,
        cwd=root,
        timeout=timeout + 60,
    )
    return proc.stdout.strip().rsplit(" ", 1)[-1]


def _job_logs(address: str, job_id: str, root: Path) -> str:
    return _bidirpen("jobs", "logs", "--address", address, job_id, cwd=root).stdout[-3000:]


def _node_ids(state: Path) -> dict[int, str]:
    proc = _bidirpen("cluster", "status", "--state-dir", str(state), "--json", cwd=state.parent)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return {int(i): node for i, node in json.loads(proc.stdout)["nodes"].items()}


def _tune_config(work: Path, name: str, storage: Path, env_steps: int = 3000) -> Path:
    return tune_experiment(
        work / "experiment.yaml",
        name,
        env_steps,
        checkpoint_every=1,
        max_failures=2,
        storage_path=str(storage),
    )


def _submit(address: str, work: Path, root: Path, mlflow_server: str, *job: str) -> str:
    proc = _bidirpen(
        "submit",
        "--address",
        address,
        "--working-dir",
        str(work),
        "--",
        "bidirpen",
        *job,
        "--config",
        "experiment.yaml",
        "--tracking-uri",
        mlflow_server,
        cwd=root,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return next(x.split()[1] for x in proc.stdout.splitlines() if x.startswith("submitted"))


def test_tune_job_through_the_jobs_api_runs_trials_on_both_nodes(
    cluster: tuple[str, Path], mlflow_server: str
) -> None:
    address, root = cluster
    work = root / "tune-job"
    work.mkdir()
    storage = root / "shared" / "ray_results"
    _tune_config(work, "cluster-tune", storage)
    job_id = _submit(address, work, root, mlflow_server, "tune")
    status = _job_status(address, job_id, 600, root)
    assert status == "SUCCEEDED", _job_logs(address, job_id, root)

    finals = [
        json.loads(p.read_text())
        for p in (storage / "tune-cluster-tune" / "final_results").iterdir()
    ]
    assert len(finals) == 2
    nodes = set(_node_ids(root / "state").values())
    assert len(nodes) == 2
    used = {f["ray_node_id"] for f in finals}
    assert used == nodes, "the two trials did not run one on each node"
    client = MlflowClient(tracking_uri=mlflow_server)
    runs = runs_of(client, "bidirpen-tests", "tune", "cluster-tune")
    assert len(runs) == 2
    assert {r.data.tags["ray_node_id"] for r in runs} == nodes
    assert all(r.info.status == "FINISHED" for r in runs)


def test_killing_the_worker_node_mid_run_still_completes_every_trial(
    tmp_path: Path, mlflow_server: str
) -> None:
    state = tmp_path / "state"
    recorded = _cluster_up(state)
    address = str(recorded["dashboard_url"])
    pids = recorded["pids"]
    assert isinstance(pids, list)
    try:
        worker_id = _node_ids(state)[1]
        work = tmp_path / "job"
        work.mkdir()
        storage = tmp_path / "shared" / "ray_results"
        # 24 iterations of ~1 s on an idle AMD EPYC core (more on the Xeon): at 6000 steps a
        # trial finished before the poll below saw it running (fresh-clone run at 23040c9).
        _tune_config(work, "cluster-failover", storage, env_steps=12000)
        job_id = _submit(address, work, tmp_path, mlflow_server, "tune")
        client = MlflowClient(tracking_uri=mlflow_server)
        deadline = time.monotonic() + 300
        next_status_check = 0.0
        on_worker = None
        before: set[tuple[int, float]] = set()
        while time.monotonic() < deadline and on_worker is None:
            for run in runs_of(client, "bidirpen-tests", "tune", "cluster-failover"):
                steps = client.get_metric_history(run.info.run_id, "score")
                # Two iterations in (a checkpoint to resume from) and still running.
                if (
                    run.data.tags.get("ray_node_id") == worker_id
                    and run.info.status == "RUNNING"
                    and len(steps) >= 2
                ):
                    on_worker = run
                    before = {(m.step, m.value) for m in steps}
            # The job's status is a CLI call of seconds: asked now and then, not every poll.
            if on_worker is None and time.monotonic() >= next_status_check:
                assert _job_status(address, job_id, 0, tmp_path) in ("PENDING", "RUNNING")
                next_status_check = time.monotonic() + 10.0
            time.sleep(0.25)
        assert on_worker is not None, "no running trial reached two iterations on the worker node"
        os.killpg(pids[1], signal.SIGKILL)  # the worker node and its processes

        status = _job_status(address, job_id, 900, tmp_path)
        assert status == "SUCCEEDED", _job_logs(address, job_id, tmp_path)
        runs = runs_of(client, "bidirpen-tests", "tune", "cluster-failover")
        assert len(runs) == 2, "a trial got a second MLflow run"
        for run in runs:
            assert run.info.status == "FINISHED"
            assert "evaluation/success_rate" in run.data.metrics
        moved = client.get_run(on_worker.info.run_id)
        assert moved.data.tags["ray_node_id"] != worker_id, "the trial did not move to the head"
        # Nothing recorded is lost: the curve keeps what it had and continues to the end.
        curve = client.get_metric_history(moved.info.run_id, "score")
        assert before <= {(m.step, m.value) for m in curve}
        assert max(m.step for m in curve) >= 12000
        trial_dir = next(
            p
            for p in (storage / "tune-cluster-failover").iterdir()
            if on_worker.data.tags["trial_name"] in p.name
        )
        iterations = [
            json.loads(x)["trial_iteration"]
            for x in (trial_dir / "result.json").read_text().splitlines()
        ]
        assert iterations.count(1) == 1, "the trial started over instead of resuming"
    finally:
        _bidirpen("cluster", "down", "--state-dir", str(state), cwd=tmp_path)


def test_dashboard_listens_on_loopback_only(cluster: tuple[str, Path]) -> None:
    address, _ = cluster
    port = address.rsplit(":", 1)[1]
    ss = shutil.which("ss")
    if ss is None:
        pytest.skip("iproute2's ss is not installed")
    listening = subprocess.run(
        [ss, "-ltnH", f"sport = :{port}"], capture_output=True, text=True, check=True
    ).stdout.split()
    local = [field for field in listening if field.endswith(f":{port}")]
    assert local, f"nothing listens on port {port}"
    assert all(addr.startswith("127.0.0.1:") for addr in local), local


def test_every_node_listens_on_the_ports_it_was_given(cluster: tuple[str, Path]) -> None:
    """`cluster up` sets every port `ray start` takes (so two clusters on one host share none):
    each one recorded for a node is one that Ray listens on."""
    _, root = cluster
    ss = shutil.which("ss")
    if ss is None:
        pytest.skip("iproute2's ss is not installed")
    listening = {
        int(row.split()[3].rsplit(":", 1)[1])
        for row in subprocess.run(
            [ss, "-ltnH"], capture_output=True, text=True, check=True
        ).stdout.splitlines()
    }
    ports = json.loads((root / "state" / "cluster.json").read_text())["ports"]
    assert len(ports) == 2
    assert {"port", "dashboard-port", "ray-client-server-port"} <= set(ports[0])
    for node in ports:
        given = {name: port for name, port in node.items() if "worker-port" not in name}
        assert {"node-manager-port", "object-manager-port", "runtime-env-agent-port"} <= set(given)
        missing = {name: port for name, port in given.items() if port not in listening}
        assert not missing, f"nothing listens on these given ports: {missing}"
        assert node["max-worker-port"] - node["min-worker-port"] >= 199


def test_tune_trials_sample_on_remote_env_runners_side_by_side(
    tmp_path: Path, mlflow_server: str
) -> None:
    """Two trials with ``num_env_runners=1`` each: RLlib's placement group per trial (1 CPU for
    the trial, 1 for its EnvRunner) lets both run at once on 2 nodes x 2 CPUs, each sampling on
    its own remote EnvRunner actor (the path where episodes cross Ray's object store)."""
    state = tmp_path / "state"
    address = str(_cluster_up(state, "--cpus-per-node", "2")["dashboard_url"])
    try:
        work = tmp_path / "job"
        work.mkdir()
        storage = tmp_path / "shared" / "ray_results"
        config = _tune_config(work, "cluster-remote-runners", storage, env_steps=3000)
        data = yaml.safe_load(config.read_text())
        data["algorithm"]["num_env_runners"] = 1
        config.write_text(yaml.safe_dump(data))
        job_id = _submit(address, work, tmp_path, mlflow_server, "tune")
        status = _job_status(address, job_id, 600, tmp_path)
        assert status == "SUCCEEDED", _job_logs(address, job_id, tmp_path)

        nodes = set(_node_ids(state).values())
        experiment = storage / "tune-cluster-remote-runners"
        finals = [json.loads(p.read_text()) for p in (experiment / "final_results").iterdir()]
        assert len(finals) == 2
        for final in finals:
            runners = final[ENV_RUNNER_NODES].split(",")
            assert len(runners) == 1, final[ENV_RUNNER_NODES]
            assert runners[0] in nodes, final[ENV_RUNNER_NODES]
            assert final[LEARNER_NODES] == ""
            assert final["env_steps"] >= 3000
            assert_grid_evaluation_metrics(final, episodes=TINY["evaluation"]["episodes"])

        # Both trials were training at the same time: their training periods overlap. A period
        # starts when the first iteration does (its result's timestamp less the iteration's
        # time: the first iteration, which starts the remote EnvRunner's sampling, took 30-47 s
        # of a ~50 s trial here) and ends with the last result.
        periods = []
        for trial_dir in (p for p in experiment.iterdir() if p.name.startswith("run_trial_")):
            rows = [json.loads(x) for x in (trial_dir / "result.json").read_text().splitlines()]
            first = min(rows, key=lambda r: r["training_iteration"])
            start = first["timestamp"] - first["time_this_iter_s"]
            periods.append((start, max(r["timestamp"] for r in rows)))
        assert len(periods) == 2
        (a_start, a_end), (b_start, b_end) = periods
        assert a_start < b_end, f"trials ran one after the other: {periods}"
        assert b_start < a_end, f"trials ran one after the other: {periods}"

        client = MlflowClient(tracking_uri=mlflow_server)
        runs = runs_of(client, "bidirpen-tests", "tune", "cluster-remote-runners")
        assert len(runs) == 2
        assert all(r.data.tags[ENV_RUNNER_NODES] in nodes for r in runs)
        assert all(r.info.status == "FINISHED" for r in runs)
    finally:
        _bidirpen("cluster", "down", "--state-dir", str(state), cwd=tmp_path)


#: How a caller without the token is refused on each port ``cluster up`` gives a node: a gRPC
#: method of the service listening there (UNAUTHENTICATED expected; an unknown method would only
#: get UNIMPLEMENTED, so each probe names a real one) or an HTTP GET (401 expected).
TOKEN_PROBES: dict[str, str] = {
    "port": "grpc:/ray.rpc.NodeInfoGcsService/GetAllNodeInfo",
    "node-manager-port": "grpc:/ray.rpc.NodeManagerService/GetNodeStats",
    "object-manager-port": "grpc:/ray.rpc.ObjectManagerService/Pull",
    "dashboard-agent-grpc-port": "grpc:/ray.rpc.ReporterService/GetTraceback",
    "ray-client-server-port": "grpc:/ray.rpc.RayletDriver/ClusterInfo",
    "worker-port": "grpc:/ray.rpc.CoreWorkerService/GetCoreWorkerStats",
    "dashboard-agent-listen-port": "http",
    "runtime-env-agent-port": "http",
}
LOOPBACK = {"127.0.0.1", "::1", "::ffff:127.0.0.1"}


def _listeners(pids: list[int]) -> dict[int, set[str]]:
    """Port -> bind addresses of every TCP listener of the cluster's processes (each node is a
    process group led by its recorded pid: raylet, GCS, agents, workers)."""
    import psutil

    found: dict[int, set[str]] = {}
    for proc in psutil.process_iter():
        try:
            if os.getpgid(proc.pid) not in pids:
                continue
            conns = proc.net_connections(kind="tcp")
        except (psutil.Error, ProcessLookupError):
            continue
        for conn in conns:
            if conn.status == psutil.CONN_LISTEN:
                found.setdefault(conn.laddr.port, set()).add(conn.laddr.ip)
    return found


def _refuses_without_token(port: int, probe: str) -> str | None:
    """None if 127.0.0.1:port refuses a caller without the token, else what it answered."""
    if probe == "http":
        import socket

        with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
            sock.sendall(b"GET / HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
            answer = sock.recv(4096)
        ok = answer.startswith(b"HTTP/1.") and b" 401 " in answer.split(b"\r\n", 1)[0]
        return None if ok or b"Unauthorized" in answer else answer[:200].decode(errors="replace")
    import grpc

    method = probe.removeprefix("grpc:")
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        call = channel.unary_unary(method, request_serializer=bytes, response_deserializer=bytes)
        try:
            call(b"", timeout=10)
        except grpc.RpcError as err:
            code = err.code()  # type: ignore[attr-defined]
            return None if code == grpc.StatusCode.UNAUTHENTICATED else f"{code.name} {method}"
    return f"answered {method}"


#: Listeners bound only to the host's own address (Ray resolves ``--node-ip-address=127.0.0.1``
#: to it): the runtime-env agent binds its node IP alone. Test traffic stays on 127.0.0.0/8, so
#: these are accounted for by role, not probed (its aiohttp app has Ray's token middleware).
OWN_ADDRESS_ONLY = {"runtime-env-agent-port"}


def test_every_listening_port_is_loopback_or_refuses_callers_without_the_token(
    cluster: tuple[str, Path],
) -> None:
    """docs/usage/cluster.md, "Ports: every listener, its bind address and who may connect":
    each listener of the cluster's processes is bound to loopback, or refuses a caller without the
    token. Probes go to 127.0.0.1 only: a wildcard listener answers there, and a listener on the
    host's own address is probed through its twin on 127.0.0.1 (Ray's agents bind both);
    :data:`OWN_ADDRESS_ONLY` lists the roles with no twin."""
    _, root = cluster
    state = json.loads((root / "state" / "cluster.json").read_text())
    role: dict[int, str] = {}
    for node in state["ports"]:
        role.update({port: name for name, port in node.items() if "worker-port" not in name})
        for port in range(node["min-worker-port"], node["max-worker-port"] + 1):
            role[port] = "worker-port"
    listeners = _listeners(state["pids"])
    assert len(listeners) >= 10, listeners  # GCS, dashboard, 2 x (raylet, agents, ...)
    exposed = {port: addrs for port, addrs in listeners.items() if addrs - LOOPBACK}
    unaccounted = {port: addrs for port, addrs in exposed.items() if port not in role}
    assert not unaccounted, f"listeners beyond loopback on ports `up` did not give: {unaccounted}"
    reachable = {
        port: addrs for port, addrs in exposed.items() if addrs & (LOOPBACK | {"0.0.0.0", "::"})
    }
    own_only = {role[port] for port in exposed.keys() - reachable.keys()}
    assert own_only <= OWN_ADDRESS_ONLY, f"bound to the host's address only: {own_only}"
    answers = {
        f"{role[port]} {port} {sorted(addrs)}": _refuses_without_token(
            port, TOKEN_PROBES[role[port]]
        )
        for port, addrs in reachable.items()
    }
    assert len(answers) >= 6, answers  # GCS, client server, 2 x (raylet, object mgr, agent)
    assert all(a is None for a in answers.values()), answers
    dashboard = int(state["dashboard_url"].rsplit(":", 1)[1])
    assert listeners[dashboard] <= LOOPBACK, listeners[dashboard]


def _processes_of(pgids: list[int], temp_dir: str) -> list[str]:
    """Processes still in a node's process group, or started with the cluster's temp dir."""
    import psutil

    left = []
    for proc in psutil.process_iter(["pid", "cmdline"]):
        try:
            in_group = os.getpgid(proc.pid) in pgids
        except ProcessLookupError:
            continue
        cmdline = " ".join(proc.info["cmdline"] or [])
        if in_group or temp_dir in cmdline:
            left.append(f"{proc.pid} {cmdline[:160]}")
    return left


def test_24_trials_4_at_a_time_all_finish_and_down_leaves_no_ray_process(
    tmp_path: Path, mlflow_server: str
) -> None:
    """Load: a 24-trial ablation (ppo x 4 variants x 6 seeds, 4 concurrent) through the Jobs API
    on a 2-node x 2-CPU cluster: every trial FINISHED with exactly one MLflow child run each, and
    `cluster down` leaves no process of the cluster behind."""
    state = tmp_path / "state"
    recorded = _cluster_up(state, "--cpus-per-node", "2")
    address = str(recorded["dashboard_url"])
    pids = [int(p) for p in recorded["pids"]]  # type: ignore[union-attr]
    temp_dir = str(recorded["temp_dir"])
    name = "cluster-load"
    try:
        work = tmp_path / "job"
        work.mkdir()
        write_experiment(
            work / "experiment.yaml",
            name,
            stop={"env_steps": 1000},
            evaluation={"episodes": 5},
            tune={"storage_path": str(tmp_path / "shared" / "ray_results")},
            ablation={
                "algorithms": ["ppo"],
                "variants": list(VARIANTS),
                "seeds": list(range(6)),
                "max_concurrent_trials": 4,
            },
        )
        job_id = _submit(address, work, tmp_path, mlflow_server, "ablate")
        status = _job_status(address, job_id, 1500, tmp_path)
        assert status == "SUCCEEDED", _job_logs(address, job_id, tmp_path)
        client = MlflowClient(tracking_uri=mlflow_server)
        runs = runs_of(client, "bidirpen-tests", "ablation", name)
        assert len(runs) == 24, [r.data.tags.get("trial_name") for r in runs]
        assert all(r.info.status == "FINISHED" for r in runs)
        assert all("evaluation/success_rate" in r.data.metrics for r in runs)
        assert len({r.data.tags[TAG_TRIAL_ID] for r in runs}) == 24
    finally:
        down = _bidirpen("cluster", "down", "--state-dir", str(state), cwd=tmp_path)
    assert down.returncode == 0, down.stderr[-2000:]
    deadline = time.monotonic() + 30
    while (left := _processes_of(pids, temp_dir)) and time.monotonic() < deadline:
        time.sleep(1.0)
    assert not left, f"processes left after cluster down: {left}"
