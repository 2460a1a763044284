"""``bidirpen cluster``: a local multi-node Ray cluster on this machine (up, down, status) and
the Slurm commands of :mod:`bidirpen_ray.cli.slurm` (sbatch, and the batch script's helpers)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from bidirpen_ray.cli.common import stdout, user_error
from bidirpen_ray.cli.slurm import cluster_record, cluster_sbatch, cluster_wait

CLUSTER_STATE_HELP = "Where the local cluster's state (ports, PIDs, logs) is kept."
_state_dir_option = click.option(
    "--state-dir",
    type=click.Path(path_type=Path),
    default=Path(".bidirpen/cluster"),
    show_default=True,
    help=CLUSTER_STATE_HELP,
)


@click.group("cluster")
def cluster() -> None:
    """Ray clusters: a local multi-node one on this machine, or a Slurm batch script."""


@cluster.command("up")
@click.option("--workers", type=click.IntRange(min=0), default=1, show_default=True)
@click.option("--cpus-per-node", type=click.IntRange(min=1), default=1, show_default=True)
@_state_dir_option
def cluster_up(workers: int, cpus_per_node: int, state_dir: Path) -> None:
    """Start a head node and WORKERS worker nodes (separate Ray processes and resources)."""
    from bidirpen_ray.cluster.local import ClusterError, up

    try:
        state = up(state_dir, workers=workers, cpus_per_node=cpus_per_node)
    except ClusterError as err:
        raise user_error(str(err)) from None
    stdout.print(
        f"cluster up: {workers + 1} nodes x {cpus_per_node} CPU, GCS {state.gcs_address}, "
        f"Jobs API {state.dashboard_url} (token auth; token in ~/.ray/auth_token)\n"
        f"submit with: bidirpen submit --address {state.dashboard_url} -- <command>"
    )


@cluster.command("down")
@_state_dir_option
def cluster_down(state_dir: Path) -> None:
    """Stop the nodes started by `bidirpen cluster up` (and only those)."""
    from bidirpen_ray.cluster.local import ClusterError, down

    try:
        stopped = down(state_dir)
    except ClusterError as err:
        raise user_error(str(err)) from None
    stdout.print(f"cluster down: {stopped} node processes stopped")


@cluster.command("status")
@_state_dir_option
@click.option("--json", "as_json", is_flag=True, help="Print the nodes as JSON.")
def cluster_status(state_dir: Path, as_json: bool) -> None:
    """The local cluster's addresses and its alive nodes (index -> Ray node id)."""
    from bidirpen_ray.cluster.local import ClusterError, node_ids, read_state

    try:
        state = read_state(state_dir)
    except ClusterError as err:
        raise user_error(str(err)) from None
    nodes = node_ids(state.dashboard_url)
    if as_json:
        click.echo(json.dumps({"dashboard_url": state.dashboard_url, "nodes": nodes}))
        return
    stdout.print(f"GCS {state.gcs_address}, Jobs API {state.dashboard_url}")
    for index in range(len(state.pids)):
        stdout.print(f"  node {index}: {nodes.get(index, 'not alive')}")


for _command in (cluster_sbatch, cluster_record, cluster_wait):
    cluster.add_command(_command)
