"""``bidirpen submit`` and ``bidirpen jobs``: Ray jobs through a cluster's Jobs API.

An unreachable Jobs API, an unknown job id or a malformed address is a user error (exit 2); a
job followed to its end exits 0 only if it SUCCEEDED.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import click
from rich.table import Table

from bidirpen_ray.cli.common import stdout, user_error


@click.command("submit", context_settings={"ignore_unknown_options": True})
@click.option("--address", required=True, help="Ray Jobs API, e.g. http://127.0.0.1:8265.")
@click.option(
    "--working-dir",
    type=click.Path(path_type=Path, exists=True, file_okay=False),
    default=Path("."),
    show_default=True,
    help="Uploaded as the job's working_dir.",
)
@click.option("--cpus", type=float, help="Entrypoint CPUs (the driver's own share).")
@click.option("--wait/--no-wait", default=False, help="Follow the job until it ends.")
@click.option("--timeout", type=float, default=3600.0, show_default=True)
@click.argument("command", nargs=-1, required=True, type=click.UNPROCESSED)
def submit_command(
    address: str,
    working_dir: Path,
    cpus: float | None,
    wait: bool,
    timeout: float,
    command: tuple[str, ...],
) -> None:
    """Submit COMMAND (after --) to a Ray cluster through the Jobs API."""
    from bidirpen_ray.cluster import jobs

    try:
        job_id = jobs.submit(address, list(command), working_dir=working_dir, num_cpus=cpus)
    except (RuntimeError, ConnectionError, ValueError) as err:
        raise user_error(f"submission to {address} failed: {err}") from None
    stdout.print(f"submitted {job_id}")
    if wait:
        status = jobs.wait(address, job_id, timeout)
        stdout.print(jobs.logs(address, job_id), end="", highlight=False, markup=False)
        stdout.print(f"{job_id}: {status}")
        if status != "SUCCEEDED":
            raise click.exceptions.Exit(1)


@click.group("jobs")
def jobs_group() -> None:
    """List, read and stop Ray jobs."""


@contextlib.contextmanager
def _jobs_api(address: str) -> Iterator[None]:
    """An unreachable Jobs API, an unknown job id or a malformed address: one line, exit 2."""
    try:
        yield
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise user_error(f"Ray Jobs API at {address}: {err}") from None


# ``jobs list``, ``logs`` and ``stop`` have no docstring on purpose: click would show it as their
# help text, and the CLI's help stays as it is.


@jobs_group.command("list")
@click.option("--address", required=True)
def jobs_list(address: str) -> None:
    from bidirpen_ray.cluster import jobs

    table = Table(title=f"Ray jobs at {address}")
    for name in ("job_id", "status", "entrypoint"):
        table.add_column(name)
    with _jobs_api(address):
        listed = jobs.list_jobs(address)
    for job in listed:
        table.add_row(job["job_id"], job["status"], job["entrypoint"])
    stdout.print(table)


@jobs_group.command("wait")
@click.option("--address", required=True)
@click.option("--timeout", type=float, default=3600.0, show_default=True)
@click.argument("job_id")
def jobs_wait(address: str, timeout: float, job_id: str) -> None:
    """Wait for JOB_ID to end; print its status; exit 0 only if it SUCCEEDED (1 if it is still
    running after TIMEOUT seconds or ended otherwise)."""
    from bidirpen_ray.cluster import jobs

    with _jobs_api(address):
        status = jobs.wait(address, job_id, timeout)
    stdout.print(f"{job_id}: {status}")
    if status != "SUCCEEDED":
        raise click.exceptions.Exit(1)


@jobs_group.command("logs")
@click.option("--address", required=True)
@click.argument("job_id")
def jobs_logs(address: str, job_id: str) -> None:
    from bidirpen_ray.cluster import jobs

    with _jobs_api(address):
        text = jobs.logs(address, job_id)
    stdout.print(text, end="", highlight=False, markup=False)


@jobs_group.command("stop")
@click.option("--address", required=True)
@click.argument("job_id")
def jobs_stop(address: str, job_id: str) -> None:
    from bidirpen_ray.cluster import jobs

    with _jobs_api(address):
        requested = jobs.stop(address, job_id)
    stdout.print(f"{job_id}: {'stop requested' if requested else 'not running'}")
