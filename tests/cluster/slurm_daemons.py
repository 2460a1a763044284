"""Start a real, throw-away Slurm cluster on this host for tests (munged + slurmctld + slurmd).

Everything lives under a caller-given directory (config, munge key, state, spool, logs; Unix
sockets go to a short ``/tmp/bpslurm-*`` directory when that path is too long); nothing in
``/etc`` is read or written and there is no accounting database (``scontrol show job`` gives the
final state, kept for ``MinJobAge=600`` s; ``log/jobcomp.txt`` records every job end). Ports are
free ports picked on 127.0.0.1; with ``CommunicationParameters=NoCtldInAddrAny,NoInAddrAny``
slurmctld, slurmd and srun listen on 127.0.0.1 only (when the host name resolves to it).

Two nodes on one host
---------------------
Debian's ``slurm-wlm`` 22.05.8 is built with ``--enable-multiple-slurmd``, so several slurmd run
on one host: each ``NodeName`` (``bp-n1``, ``bp-n2`` ...) has its own ``Port=``,
``NodeAddr=127.0.0.1`` and ``NodeHostname=<hostname>``, each slurmd is started as
``slurmd -N <name>``, and spool, pid and log paths use ``%n``. :func:`multiple_slurmd_supported`
probes the build; without it :func:`slurm_cluster` falls back to one node named after the host
with all CPUs, so ``len(SlurmCluster.node_names) == 1``.

CPUs per node default to ``os.cpu_count() // nodes`` (1 each on a 2-core machine): a
``--nodes=2`` job then takes the whole cluster, and Slurm never hands out more CPUs than the
host has. ``cpus_per_node`` overcommits (``SlurmdParameters=config_overrides`` makes slurmd
report the configured, not the detected, hardware).

Requeue
-------
Slurm gives a requeued job ``BeginTime`` = requeue time + ``cred_expire`` + 1 s (the revoked launch
credential must expire first; 120 s by default, 5 s here via ``AuthInfo=cred_expire=5``, the
minimum), so it restarts about 6 s after ``scontrol requeue`` (``sched_interval=1`` makes the
scheduler notice at once; with the default 60 s it took about 20 s).
:meth:`SlurmCluster.start_now` (``scontrol update JobId=<id> StartTime=now+2``) cuts that to
about 2 s. Starting it in the very second of the requeue fails the job ("Job credential
revoked").

Teardown
--------
Jobs are cancelled, then slurmd, slurmctld and munged get SIGTERM (SIGKILL after 10 s). Every
daemon, client and job started through :attr:`SlurmCluster.env` carries ``MARKER_ENV``; any such
process still alive at the end (e.g. a job step that outlived slurmd) is killed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

SLURM_PLUGIN_DIRS = (
    "/usr/lib/x86_64-linux-gnu/slurm-wlm",
    "/usr/lib/*/slurm-wlm",
    "/usr/lib64/slurm",
)
MARKER_ENV = "BIDIRPEN_SLURM_TEST_ROOT"
"""Set in every daemon's and client's environment, so teardown can find stray job processes."""

FINAL_STATES = frozenset(
    {
        "BOOT_FAIL",
        "CANCELLED",
        "COMPLETED",
        "DEADLINE",
        "FAILED",
        "NODE_FAIL",
        "OUT_OF_MEMORY",
        "PREEMPTED",
        "TIMEOUT",
    }
)
"""Job states after which a job will not run again (REQUEUED / REQUEUE_HOLD are not final)."""

_BINARIES = ("munged", "mungekey", "slurmctld", "slurmd", "sbatch", "squeue", "scontrol")
_MAX_UNIX_SOCKET_DIR = 60  # AF_UNIX paths are limited to 107 bytes; slurmd adds "<node>_<job>.<n>"
_CRED_EXPIRE_S = 5


def slurm_available() -> bool:
    """Whether the munge and Slurm daemons and clients this module needs are installed."""
    return all(shutil.which(b) or Path("/usr/sbin", b).exists() for b in _BINARIES)


def multiple_slurmd_supported() -> bool:
    """Whether this Slurm was built with ``--enable-multiple-slurmd`` (several slurmd per host).

    The build flag leaves no runtime switch, but code compiled only under ``MULTIPLE_SLURMD``
    (accepting a replayed munge credential, which happens when several slurmd share a munged)
    leaves its log message in ``auth_munge.so``.
    """
    for pattern in SLURM_PLUGIN_DIRS:
        for plugin_dir in sorted(Path("/").glob(pattern.lstrip("/"))):
            with contextlib.suppress(OSError):
                return (
                    b"expected in multiple slurmd mode"
                    in (plugin_dir / "auth_munge.so").read_bytes()
                )
    return False


def _which(name: str) -> str:
    found = shutil.which(name) or shutil.which(name, path="/usr/sbin:/usr/bin:/sbin:/bin")
    if found is None:
        raise FileNotFoundError(f"{name} is not installed")
    return found


def _free_ports(count: int) -> list[int]:
    """``count`` distinct TCP ports that are free on 127.0.0.1 right now."""
    socks: list[socket.socket] = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _resolves_to_loopback(hostname: str) -> bool:
    try:
        return socket.gethostbyname(hostname) == "127.0.0.1"
    except OSError:
        return False


def _tail(path: Path, lines: int = 30) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return f"--- {path}: (missing)"
    return f"--- {path} (last {lines} lines)\n" + "\n".join(text[-lines:])


def parse_scontrol_record(text: str) -> dict[str, str]:
    """Parse one ``scontrol show -o`` record (``Key=Value`` pairs, values without spaces)."""
    out: dict[str, str] = {}
    for match in re.finditer(r"(\S+?)=(\S*)", text):
        out.setdefault(match.group(1), match.group(2))
    return out


@dataclasses.dataclass(frozen=True)
class SlurmCluster:
    """A running test cluster; use it through :func:`slurm_cluster`."""

    root: Path
    """Directory holding config, state and logs."""
    env: dict[str, str]
    """``os.environ`` plus ``SLURM_CONF`` (and a marker); pass it to every Slurm client."""
    node_names: list[str]
    conf_path: Path
    log_dir: Path
    partition: str
    munge_socket: Path
    cpus_per_node: int
    hostname: str

    def run(
        self,
        args: Sequence[str],
        *,
        check: bool = False,
        timeout: float = 60,
        **kw: Any,
    ) -> subprocess.CompletedProcess[str]:
        """Run a Slurm client (``["sbatch", ...]``) with this cluster's environment."""
        kw.setdefault("env", self.env)
        kw.setdefault("capture_output", True)
        proc: subprocess.CompletedProcess[str] = subprocess.run(
            list(args), text=True, timeout=timeout, check=False, **kw
        )
        if check and proc.returncode != 0:
            raise RuntimeError(
                f"{' '.join(args)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}"
            )
        return proc

    def sbatch(self, script: str | Path, *options: str, timeout: float = 60) -> int:
        """Submit a batch script (a path, or the script's text) and return the job id."""
        args = ["sbatch", "--parsable", f"--partition={self.partition}", *options]
        if isinstance(script, Path):
            proc = self.run([*args, str(script)], check=True, timeout=timeout)
        else:
            proc = self.run(args, input=script, check=True, timeout=timeout)
        return int(proc.stdout.strip().split(";")[0])

    def job_info(self, job_id: int | str) -> dict[str, str] | None:
        """``scontrol show job -o`` as a dict; None once Slurm has forgotten the job."""
        proc = self.run(["scontrol", "show", "job", "-o", str(job_id)])
        if proc.returncode != 0 or "JobId=" not in proc.stdout:
            return None
        return parse_scontrol_record(proc.stdout.splitlines()[0])

    def job_state(self, job_id: int | str) -> str | None:
        """The job's ``JobState`` (``PENDING``, ``RUNNING``, ``COMPLETED`` ...), or None."""
        info = self.job_info(job_id)
        return None if info is None else info.get("JobState")

    def wait_state(
        self,
        job_id: int | str,
        states: set[str] | frozenset[str],
        timeout: float = 120,
        poll: float = 0.2,
    ) -> str:
        """Poll ``scontrol`` until the job reaches one of ``states``; return that state."""
        deadline = time.monotonic() + timeout
        state: str | None = None
        while time.monotonic() < deadline:
            state = self.job_state(job_id)
            if state is not None and state in states:
                return state
            time.sleep(poll)
        raise TimeoutError(f"job {job_id} still {state} after {timeout}s (wanted {states})")

    def wait_job(self, job_id: int | str, timeout: float = 120) -> str:
        """Wait until the job is in a final state (``COMPLETED``, ``FAILED`` ...); return it.

        Relies on ``MinJobAge=600`` keeping finished jobs visible to ``scontrol``.
        """
        return self.wait_state(job_id, FINAL_STATES, timeout=timeout)

    def start_now(self, job_id: int | str, delay: int = 2) -> None:
        """Let a pending (e.g. requeued) job start ``delay`` seconds from now, skipping the
        ``cred_expire + 1`` s requeue delay, and release it if held.

        ``delay`` must be >= 1: slurmd refuses a launch credential created in the same second
        as the requeue revoked the previous one ("Job credential revoked"), and slurmctld then
        fails the job instead of requeueing it.
        """
        if delay < 1:
            raise ValueError("delay must be >= 1 s (see docstring)")
        self.run(["scontrol", "update", f"JobId={job_id}", f"StartTime=now+{delay}"], check=True)
        info = self.job_info(job_id) or {}
        if info.get("Priority") == "0" or "Held" in info.get("Reason", ""):
            self.run(["scontrol", "release", str(job_id)], check=True)

    def node_states(self) -> dict[str, str]:
        """``{node name: State}`` as ``scontrol show nodes`` reports it."""
        proc = self.run(["scontrol", "show", "nodes", "-o"])
        states: dict[str, str] = {}
        for line in proc.stdout.splitlines():
            rec = parse_scontrol_record(line)
            if "NodeName" in rec:
                states[rec["NodeName"]] = rec.get("State", "")
        return states

    def cancel_all(self) -> None:
        """``scancel`` every job in the cluster."""
        self.run(["scancel", "--full", f"--partition={self.partition}"])
        self.run(["scancel", "--full", "--user", str(os.getuid())])

    def daemon_logs(self, lines: int = 30) -> str:
        """The tail of every daemon log (for error messages)."""
        paths = sorted([*self.log_dir.glob("*.log"), *self.log_dir.glob("*.out")])
        return "\n".join(_tail(p, lines) for p in paths)


def _write_slurm_conf(
    *,
    path: Path,
    cluster_name: str,
    hostname: str,
    ctld_port: int,
    node_ports: dict[str, int],
    cpus_per_node: int,
    partition: str,
    state_dir: Path,
    spool_dir: Path,
    run_dir: Path,
    log_dir: Path,
    munge_socket: Path,
    extra_conf: Sequence[str],
) -> None:
    """Write slurm.conf (plus an empty plugstack.conf) for the given nodes and ports."""
    lines = [
        f"ClusterName={cluster_name}",
        f"SlurmctldHost={hostname}(127.0.0.1)",
        f"SlurmctldPort={ctld_port}",
        f"SlurmdPort={next(iter(node_ports.values()))}",
        "SlurmUser=root",
        "SlurmdUser=root",
        "AuthType=auth/munge",
        "CredType=cred/munge",
        f"AuthInfo=socket={munge_socket},cred_expire={_CRED_EXPIRE_S}",
        f"StateSaveLocation={state_dir}",
        f"SlurmdSpoolDir={spool_dir}/%n",
        f"SlurmctldPidFile={run_dir}/slurmctld.pid",
        f"SlurmdPidFile={run_dir}/slurmd-%n.pid",
        f"SlurmctldLogFile={log_dir}/slurmctld.log",
        f"SlurmdLogFile={log_dir}/slurmd-%n.log",
        "SlurmctldDebug=info",
        "SlurmdDebug=info",
        f"PlugStackConfig={path.parent / 'plugstack.conf'}",
        "ProctrackType=proctrack/linuxproc",
        "TaskPlugin=task/none",
        "JobAcctGatherType=jobacct_gather/none",
        "AccountingStorageType=accounting_storage/none",
        "JobCompType=jobcomp/filetxt",
        f"JobCompLoc={log_dir}/jobcomp.txt",
        "SwitchType=switch/none",
        "MpiDefault=none",
        "MailProg=/bin/true",
        "SelectType=select/cons_tres",
        "SelectTypeParameters=CR_CPU",
        "SchedulerType=sched/backfill",
        "SchedulerParameters=bf_interval=1,sched_interval=1,sched_min_interval=100000",
        "SlurmdParameters=config_overrides",
        "ReturnToService=2",
        "KillWait=5",
        "JobRequeue=1",
        "MinJobAge=600",
        "SlurmctldTimeout=30",
        "SlurmdTimeout=60",
        "InactiveLimit=0",
        "Waittime=0",
        "MessageTimeout=10",
    ]
    if _resolves_to_loopback(hostname):
        # Bind slurmctld, slurmd and srun to what the host name resolves to, not INADDR_ANY.
        lines.append("CommunicationParameters=NoCtldInAddrAny,NoInAddrAny")
    else:
        log.warning(
            "%s does not resolve to 127.0.0.1: Slurm daemons listen on all addresses", hostname
        )
    lines.extend(extra_conf)
    for name, port in node_ports.items():
        lines.append(
            f"NodeName={name} NodeAddr=127.0.0.1 NodeHostname={hostname} Port={port}"
            f" CPUs={cpus_per_node} RealMemory=1000 State=UNKNOWN"
        )
    lines.append(
        f"PartitionName={partition} Nodes={','.join(node_ports)} Default=YES"
        " MaxTime=INFINITE State=UP OverSubscribe=NO"
    )
    path.write_text("\n".join(lines) + "\n")
    (path.parent / "plugstack.conf").write_text("")


class _Daemons:
    """The daemon processes of one cluster, started in order and stopped in reverse."""

    def __init__(self, log_dir: Path, env: dict[str, str]) -> None:
        self.log_dir = log_dir
        self.env = env
        self.procs: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(self, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        log.debug("starting %s: %s", name, " ".join(args))
        with (self.log_dir / f"{name}.out").open("ab") as out:
            proc = subprocess.Popen(
                args,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                env=self.env,
                start_new_session=True,
            )
        self.procs.append((name, proc))
        return proc

    def check_alive(self) -> None:
        for name, proc in self.procs:
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with {proc.returncode}")

    def stop(self, grace: float = 10) -> None:
        for name, proc in reversed(self.procs):
            _stop_group(name, proc, grace)
        self.procs.clear()


def _stop_group(name: str, proc: subprocess.Popen[bytes], grace: float) -> None:
    """SIGTERM the process (and its session's group), then SIGKILL after ``grace`` seconds."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            log.warning("%s (pid %d) ignored SIGTERM; killing it", name, proc.pid)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5)


def _marked_pids(marker: str) -> list[int]:
    """Processes (other than this one and its ancestors) whose environment carries ``marker``."""
    ours = {os.getpid()}
    pid = os.getpid()
    with contextlib.suppress(OSError, ValueError, IndexError):
        while pid > 1:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
            ours.add(pid)
    needle = f"{MARKER_ENV}={marker}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) in ours:
            continue
        try:
            environ = (entry / "environ").read_bytes()
        except OSError:
            continue
        if needle in environ.split(b"\0"):
            found.append(int(entry.name))
    return found


def _describe(pids: list[int]) -> str:
    out = []
    for pid in pids:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            cmd = "?"
        out.append(f"{pid} ({cmd.strip()[:80]})")
    return ", ".join(out)


def _kill_marked(marker: str, grace: float = 5) -> None:
    """SIGTERM, then SIGKILL, stray job steps / slurmstepd left behind by this cluster."""
    deadline = time.monotonic() + grace  # slurmstepd may still be finishing a cancelled job
    while (pids := _marked_pids(marker)) and time.monotonic() < deadline:
        time.sleep(0.1)
    if not pids:
        return
    log.warning("killing stray processes of the test cluster: %s", _describe(pids))
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, sig)
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline:
            pids = _marked_pids(marker)
            if not pids:
                return
            time.sleep(0.1)


def _wait_for(what: str, predicate: Any, timeout: float, daemons: _Daemons) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        daemons.check_alive()
        if predicate():
            return
        time.sleep(0.2)
    raise TimeoutError(f"timed out after {timeout}s waiting for {what}")


@contextlib.contextmanager
def slurm_cluster(
    root: Path,
    nodes: int = 2,
    *,
    cpus_per_node: int | None = None,
    partition: str = "debug",
    cluster_name: str = "bptest",
    timeout: float = 60,
    extra_conf: Sequence[str] = (),
) -> Iterator[SlurmCluster]:
    """Start munged, slurmctld and ``nodes`` slurmd under ``root``; stop them all on exit.

    Yields once every node is IDLE. ``nodes`` > 1 needs a multiple-slurmd build (see
    :func:`multiple_slurmd_supported`); without one a single node named after the host is
    started with all CPUs. ``cpus_per_node`` defaults to ``os.cpu_count() // nodes`` (at
    least 1). On exit, jobs are cancelled, then slurmd, slurmctld and munged get SIGTERM (then
    SIGKILL), and any process still carrying the cluster's marker environment is killed.

    Raises:
        RuntimeError: a daemon died or the nodes did not become IDLE within ``timeout``
            (the message ends with the tail of the daemon logs).
    """
    if nodes < 1:
        raise ValueError("nodes must be >= 1")
    root = Path(root).resolve()
    multiple = multiple_slurmd_supported()
    hostname = socket.gethostname().split(".")[0]
    if nodes > 1 and not multiple:
        log.warning("this Slurm cannot run several slurmd per host; starting one node")
        nodes = 1
    node_names = [f"bp-n{i + 1}" for i in range(nodes)] if multiple else [hostname]
    ncpu = os.cpu_count() or 1
    cpus = cpus_per_node or max(1, ncpu // nodes)

    etc_dir, log_dir, state_dir = root / "etc", root / "log", root / "state"
    for d in (etc_dir, log_dir, state_dir):
        d.mkdir(parents=True, exist_ok=True)
    # Unix sockets (munged's, slurmd's per-step ones) need a short path.
    short_dir: Path | None = None
    if len(str(root)) > _MAX_UNIX_SOCKET_DIR - len("/run"):
        short_dir = Path(tempfile.mkdtemp(prefix="bpslurm-"))
        run_dir = short_dir
    else:
        run_dir = root / "run"
        run_dir.mkdir(exist_ok=True)
    spool_dir = run_dir / "spool"
    spool_dir.mkdir(exist_ok=True)
    for name in node_names:
        (spool_dir / name).mkdir(exist_ok=True)
    os.chmod(run_dir, 0o711)  # munged wants its socket dir traversable

    key_file = etc_dir / "munge.key"
    munge_socket = run_dir / "munge.sock"
    conf_path = etc_dir / "slurm.conf"
    ports = _free_ports(1 + nodes)
    node_ports = dict(zip(node_names, ports[1:], strict=True))
    _write_slurm_conf(
        path=conf_path,
        cluster_name=cluster_name,
        hostname=hostname,
        ctld_port=ports[0],
        node_ports=node_ports,
        cpus_per_node=cpus,
        partition=partition,
        state_dir=state_dir,
        spool_dir=spool_dir,
        run_dir=run_dir,
        log_dir=log_dir,
        munge_socket=munge_socket,
        extra_conf=extra_conf,
    )
    marker = str(root)
    env = {**os.environ, "SLURM_CONF": str(conf_path), MARKER_ENV: marker}
    for var in [v for v in env if v.startswith(("SLURM_", "SBATCH_", "SRUN_", "SALLOC_"))]:
        if var != "SLURM_CONF":
            del env[var]
    cluster = SlurmCluster(
        root=root,
        env=env,
        node_names=node_names,
        conf_path=conf_path,
        log_dir=log_dir,
        partition=partition,
        munge_socket=munge_socket,
        cpus_per_node=cpus,
        hostname=hostname,
    )
    daemons = _Daemons(log_dir, env)
    try:
        subprocess.run(
            [_which("mungekey"), "--create", "--force", f"--keyfile={key_file}"],
            check=True,
            capture_output=True,
        )
        key_file.chmod(0o400)
        daemons.start(
            "munged",
            [
                _which("munged"),
                "--foreground",
                "--force",
                f"--key-file={key_file}",
                f"--socket={munge_socket}",
                f"--pid-file={run_dir}/munged.pid",
                f"--log-file={log_dir}/munged.log",
                f"--seed-file={state_dir}/munged.seed",
                "--num-threads=4",
            ],
        )
        _wait_for("the munge socket", munge_socket.exists, 10, daemons)
        daemons.start("slurmctld", [_which("slurmctld"), "-D", "-i", "-f", str(conf_path)])
        _wait_for(
            "slurmctld",
            lambda: cluster.run(["scontrol", "ping"], timeout=15).stdout.count("is UP") > 0,
            timeout,
            daemons,
        )
        for name in node_names:
            args = [_which("slurmd"), "-D", "-f", str(conf_path)]
            daemons.start(f"slurmd-{name}.proc", [*args, "-N", name] if multiple else args)

        def all_idle() -> bool:
            states = cluster.node_states()
            return all(states.get(n, "").split("+")[0] == "IDLE" for n in node_names)

        _wait_for("all nodes IDLE", all_idle, timeout, daemons)
    except (RuntimeError, TimeoutError, OSError, subprocess.SubprocessError) as exc:
        detail = cluster.daemon_logs()
        with contextlib.suppress(Exception):
            detail += f"\n--- node states: {cluster.node_states()}"
        _teardown(cluster, daemons, marker, short_dir)
        raise RuntimeError(f"test Slurm cluster did not start: {exc}\n{detail}") from exc
    log.info("test Slurm cluster up: nodes %s, %d CPUs each, conf %s", node_names, cpus, conf_path)
    try:
        yield cluster
    finally:
        _teardown(cluster, daemons, marker, short_dir)


def _teardown(
    cluster: SlurmCluster, daemons: _Daemons, marker: str, short_dir: Path | None
) -> None:
    """Cancel jobs, stop the daemons (slurmd, slurmctld, munged), kill stray job processes."""
    names = [n for n, _ in daemons.procs]
    if "slurmctld" in names:
        with contextlib.suppress(Exception):
            cluster.cancel_all()
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline:
                out = cluster.run(["squeue", "-h", "-o", "%i"], timeout=10).stdout
                if not out.strip():
                    break
                time.sleep(0.2)
    daemons.stop()
    _kill_marked(marker)
    if short_dir is not None:
        shutil.rmtree(short_dir, ignore_errors=True)
    log.info("test Slurm cluster under %s stopped", cluster.root)
