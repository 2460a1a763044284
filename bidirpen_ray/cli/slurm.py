"""The Slurm side of ``bidirpen cluster``: ``sbatch`` renders the batch script that runs a job on
a Ray cluster across the allocation; ``record`` and ``wait`` are the script's own (hidden) steps.

:mod:`bidirpen_ray.cli.cluster` adds these commands to the ``cluster`` group.
"""

from __future__ import annotations

from pathlib import Path

import click

from bidirpen_ray.cli.common import load_experiment, stdout, user_error


@click.command("sbatch", context_settings={"ignore_unknown_options": True})
@click.option("--nodes", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--cpus-per-node", type=click.IntRange(min=1), default=2, show_default=True)
@click.option("--gpus-per-node", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--time", "time_limit", default="01:00:00", show_default=True, help="Slurm --time.")
@click.option("--partition", help="Slurm partition.")
@click.option("--account", help="Slurm account.")
@click.option("--job-name", default="bidirpen", show_default=True)
@click.option(
    "--shared",
    type=click.Path(path_type=Path),
    required=True,
    help="Folder on the shared file system: Tune storage, job records, logs, tokens.",
)
@click.option(
    "--mlflow-uri",
    required=True,
    help="MLflow tracking server the driver records into, e.g. http://mlflow.internal:5000.",
)
@click.option(
    "--setup",
    multiple=True,
    help="A shell line run first on the node (e.g. 'module load python/3.11', "
    "'source ~/venvs/bidirpen/bin/activate'); repeatable.",
)
@click.option(
    "--signal-lead",
    "signal_lead_s",
    type=click.IntRange(min=60),
    default=300,
    show_default=True,
    help="Seconds before the time limit when Slurm sends USR1 (checkpoint, stop, requeue).",
)
@click.option("--max-restarts", type=click.IntRange(min=0), default=3, show_default=True)
@click.option(
    "--bind",
    type=click.Choice(["internal", "loopback"]),
    default="internal",
    show_default=True,
    help="Address Ray nodes use: each node's internal address, or 127.0.0.1 (one-host runs).",
)
@click.option(
    "--dashboard",
    "dashboard_bind",
    type=click.Choice(["loopback", "internal"]),
    default="loopback",
    show_default=True,
    help="Where the dashboard / Jobs API listens on the head node.",
)
@click.option("--node-tmp", default="/tmp", show_default=True, help="Node-local temp root.")
@click.option("--port-min", type=int, default=20000, show_default=True)
@click.option("--port-slots", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--out", type=click.Path(path_type=Path), help="Write here instead of stdout.")
@click.argument("command", nargs=-1, required=True, type=click.UNPROCESSED)
def cluster_sbatch(
    nodes: int,
    cpus_per_node: int,
    gpus_per_node: int,
    time_limit: str,
    partition: str | None,
    account: str | None,
    job_name: str,
    shared: Path,
    mlflow_uri: str,
    setup: tuple[str, ...],
    signal_lead_s: int,
    max_restarts: int,
    bind: str,
    dashboard_bind: str,
    node_tmp: str,
    port_min: int,
    port_slots: int,
    out: Path | None,
    command: tuple[str, ...],
) -> None:
    """Render the Slurm batch script running COMMAND (`bidirpen tune|ablate ...`) on a Ray
    cluster across the allocation; submit it with `sbatch`. See docs/usage/cluster.md."""
    from bidirpen_ray.cluster.sbatch import SbatchError, SbatchSpec, render

    spec = SbatchSpec(
        command=list(command),
        shared=shared,
        mlflow_uri=mlflow_uri,
        nodes=nodes,
        cpus_per_node=cpus_per_node,
        gpus_per_node=gpus_per_node,
        time=time_limit,
        partition=partition,
        account=account,
        job_name=job_name,
        setup=list(setup),
        signal_lead_s=signal_lead_s,
        max_restarts=max_restarts,
        bind=bind,
        dashboard_bind=dashboard_bind,
        node_tmp=node_tmp,
        port_min=port_min,
        port_slots=port_slots,
    )
    grace = None
    try:
        if "--config" in command[:-1]:
            # The experiment is checked here, not an hour later on the cluster.
            exp = load_experiment(Path(command[command.index("--config") + 1]), (), [])
            grace = exp.tune.preempt_grace_s
        script = render(spec, grace)
    except SbatchError as err:
        raise user_error(f"bidirpen cluster sbatch: {err}") from None
    try:
        # Slurm opens --output before the script runs: its folder must exist at submission.
        (shared / "logs").mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as err:
        raise user_error(f"bidirpen cluster sbatch: --shared {shared}: {err.strerror}") from None
    if out is None:
        click.echo(script, nl=False)
    else:
        out.write_text(script)
        out.chmod(0o700)
        stdout.print(f"wrote {out}; submit it with: sbatch {out}")


@click.command("record", hidden=True)
@click.option("--file", "path", type=click.Path(path_type=Path), required=True)
@click.option("--job-id", required=True)
@click.option("--event", type=click.Choice(["start", "end"]), required=True)
@click.option("--restart", type=int, default=0)
@click.option("--commit")
@click.option("--nodes")
@click.option("--command")
@click.option("--exit-status", type=int)
@click.option("--outcome")
def cluster_record(
    path: Path,
    job_id: str,
    event: str,
    restart: int,
    commit: str | None,
    nodes: str | None,
    command: str | None,
    exit_status: int | None,
    outcome: str | None,
) -> None:
    """Append a start / end line to the jobs record (called by the batch script)."""
    from bidirpen_ray.cluster.job_record import append

    append(
        path,
        event,
        job_id,
        restart_count=restart,
        git_commit=commit,
        nodes=nodes,
        command=command,
        exit_status=exit_status,
        outcome=outcome,
    )


@click.command("wait", hidden=True)
@click.option("--address", required=True, help="GCS address HOST:PORT.")
@click.option("--nodes", "count", type=click.IntRange(min=1), required=True)
@click.option("--timeout", type=float, default=180.0, show_default=True)
def cluster_wait(address: str, count: int, timeout: float) -> None:
    """Wait until COUNT nodes of the cluster at ADDRESS are alive (called by the batch script)."""
    from bidirpen_ray.cluster.nodes import wait_for_nodes

    try:
        alive = wait_for_nodes(address, count, timeout)
    except ValueError as err:
        raise user_error(str(err)) from None
    if alive < count:
        raise user_error(f"only {alive} of {count} Ray nodes alive at {address}")
