"""Render the Slurm batch script that runs a tune / ablation job on a Ray cluster of its own
(``bidirpen cluster sbatch``; the template is ``templates/ray_tune.sbatch``).

The script is the usual Ray-on-Slurm shape (the head on the first node and one worker per other
node, each its own ``srun`` step), plus what a shared site needs:

* a port range per job (``SLURM_JOB_ID`` picks one of ``port_slots`` ranges) and a block per node
  inside it, so two jobs, or two nodes of one job, sharing a host do not collide;
* a short node-local temp dir per node (Ray's socket paths must stay under ~107 characters);
* token authentication with a token of the job, file mode 0600, in the shared job folder;
* the dashboard / Jobs API on loopback (default) or the head's internal address, never 0.0.0.0;
* ``--signal=B:USR1@lead`` trapped and forwarded to the driver, which checkpoints and stops
  (tune/preemption.py); the script then requeues the job, up to ``max_restarts`` times
  (``SLURM_RESTART_COUNT``), and the requeued run continues the experiment (``--auto-resume``);
* every start and end (git commit, nodes, exit status, outcome) appended to
  ``<shared>/jobs.jsonl`` (cluster/job_record.py).

The template uses ``{{name}}`` placeholders (bash has ``$`` everywhere); every placeholder must be
filled, and an unknown one is an error.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path

from bidirpen_ray.tune.preemption import PREEMPTED_EXIT

TEMPLATE = "ray_tune.sbatch"
_PLACEHOLDER = re.compile(r"\{\{(\w+)\}\}")
_TIME = re.compile(r"^(\d+-)?\d{1,2}(:\d{2}){0,2}$|^\d+$")
_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")
#: Ports of one node inside a job's range: 10 fixed ones, the rest for Ray's worker processes.
NODE_BLOCK = 200
#: Nodes of one job that may share a host (each gets its own port block).
NODES_PER_HOST = 8
JOB_COMMANDS = ("tune", "ablate")


class SbatchError(ValueError):
    """An option of ``bidirpen cluster sbatch`` is out of range (the message names it)."""


@dataclass(frozen=True)
class SbatchSpec:
    """What ``bidirpen cluster sbatch`` puts into the batch script (see its ``--help``)."""

    command: list[str]
    shared: Path
    mlflow_uri: str
    nodes: int = 1
    cpus_per_node: int = 2
    gpus_per_node: int = 0
    time: str = "01:00:00"
    partition: str | None = None
    account: str | None = None
    job_name: str = "bidirpen"
    setup: list[str] = field(default_factory=list)
    signal_lead_s: int = 300
    max_restarts: int = 3
    bind: str = "internal"
    dashboard_bind: str = "loopback"
    node_tmp: str = "/tmp"
    port_min: int = 20000
    port_slots: int = 20

    @property
    def port_stride(self) -> int:
        return 10 + NODE_BLOCK * NODES_PER_HOST


def validate(spec: SbatchSpec, grace_s: float | None = None) -> None:
    """Raise :class:`SbatchError` naming the option and what it allows.

    Args:
        grace_s: The experiment's ``tune.preempt_grace_s``; the signal lead must leave room for
            it and for stopping Ray.
    """
    if (
        len(spec.command) < 2
        or spec.command[0] != "bidirpen"
        or spec.command[1] not in (JOB_COMMANDS)
    ):
        raise SbatchError(
            "the command after -- must be `bidirpen tune ...` or `bidirpen ablate ...` (the "
            f"jobs that checkpoint and resume); got {shlex.join(spec.command) or 'nothing'}"
        )
    if "--resume" in spec.command or "--auto-resume" in spec.command:
        raise SbatchError("leave --resume out of the command: the script adds --auto-resume")
    if not spec.shared.is_absolute():
        raise SbatchError(
            f"--shared must be an absolute path on the shared file system: {spec.shared}"
        )
    if not _TIME.match(spec.time):
        raise SbatchError(
            f"--time {spec.time!r}: use Slurm's forms, e.g. 30, 04:00:00 or 1-12:00:00"
        )
    for option, value in (("--partition", spec.partition), ("--account", spec.account)):
        if value is not None and not _NAME.match(value):
            raise SbatchError(f"{option} {value!r}: letters, digits, '_', '.', '-' only")
    if not _NAME.match(spec.job_name):
        raise SbatchError(f"--job-name {spec.job_name!r}: letters, digits, '_', '.', '-' only")
    if spec.bind not in ("internal", "loopback"):
        raise SbatchError(f"--bind {spec.bind!r}: internal or loopback")
    if spec.dashboard_bind not in ("internal", "loopback"):
        raise SbatchError(f"--dashboard {spec.dashboard_bind!r}: internal or loopback")
    if spec.bind == "loopback" and spec.dashboard_bind == "internal":
        raise SbatchError("--dashboard internal needs --bind internal")
    last = spec.port_min + spec.port_slots * spec.port_stride
    if spec.port_min < 1024 or last > 65535:
        raise SbatchError(
            f"--port-min {spec.port_min} with --port-slots {spec.port_slots} spans "
            f"{spec.port_min}-{last}; it must lie within 1024-65535 "
            f"({spec.port_stride} ports per slot)"
        )
    if len(spec.node_tmp) > 40 or not spec.node_tmp.startswith("/"):
        raise SbatchError(
            f"--node-tmp {spec.node_tmp!r}: an absolute node-local path of at most 40 "
            "characters (Ray's socket paths must stay under ~107)"
        )
    if grace_s is not None and spec.signal_lead_s < grace_s + 60:
        raise SbatchError(
            f"--signal-lead {spec.signal_lead_s} s leaves no room for the experiment's "
            f"tune.preempt_grace_s = {grace_s:.0f} s plus a minute to stop Ray; use at least "
            f"{int(grace_s) + 60}"
        )


def render(spec: SbatchSpec, grace_s: float | None = None) -> str:
    """The batch script for ``spec`` (validated first)."""
    validate(spec, grace_s)
    log_dir = spec.shared / "logs"
    values = {
        "rendered_at": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "job_name": spec.job_name,
        "nodes": str(spec.nodes),
        "cpus_per_node": str(spec.cpus_per_node),
        "gpu_directive": (
            f"#SBATCH --gpus-per-node={spec.gpus_per_node}\n" if spec.gpus_per_node else ""
        ),
        "gpus_per_node": str(spec.gpus_per_node),
        "time": spec.time,
        "partition_directive": f"#SBATCH --partition={spec.partition}\n" if spec.partition else "",
        "account_directive": f"#SBATCH --account={spec.account}\n" if spec.account else "",
        "log_dir": shlex.quote(str(log_dir)),
        "signal_lead_s": str(spec.signal_lead_s),
        "max_restarts": str(spec.max_restarts),
        "setup": "\n".join(spec.setup) if spec.setup else "# (none: bidirpen is on PATH)",
        "shared": shlex.quote(str(spec.shared)),
        "mlflow_uri": shlex.quote(spec.mlflow_uri),
        "command": shlex.join(spec.command),
        "command_quoted": shlex.quote(shlex.join(spec.command)),
        "port_min": str(spec.port_min),
        "port_slots": str(spec.port_slots),
        "port_stride": str(spec.port_stride),
        "node_block": str(NODE_BLOCK),
        "nodes_per_host": str(NODES_PER_HOST),
        "bind": spec.bind,
        "dashboard_bind": spec.dashboard_bind,
        "node_tmp": shlex.quote(spec.node_tmp),
        "preempted_exit": str(PREEMPTED_EXIT),
    }
    template = resources.files("bidirpen_ray.cluster").joinpath("templates", TEMPLATE).read_text()

    def fill(match: re.Match[str]) -> str:
        name = match.group(1)
        if name not in values:
            raise KeyError(f"template {TEMPLATE} has an unknown placeholder {{{{{name}}}}}")
        return values[name]

    return _PLACEHOLDER.sub(fill, template)
