"""``bidirpen demos``: make demonstrations with ManiSkill's motion planners and inspect demo files
(ManiSkill's trajectory format, .h5 + .json)."""

from __future__ import annotations

from pathlib import Path

import click
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from bidirpen_ray.cli.common import console, stdout, user_error


@click.group("demos")
def demos() -> None:
    """Make and inspect demonstrations (ManiSkill's trajectory format, .h5 + .json)."""


@demos.command("generate")
@click.option("--env", "env_id", required=True, help="ManiSkill task id, e.g. PickCube-v1.")
@click.option("-n", "--num", "num_demos", type=click.IntRange(min=1), default=20, show_default=True)
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=Path("demos"),
    show_default=True,
    help="An .h5 path, or a directory: DIR/<task>/motionplanning/trajectory.h5.",
)
@click.option("--seed", "start_seed", type=int, default=0, show_default=True, help="First seed.")
@click.option("--max-attempts", type=click.IntRange(min=1), help="Seeds to try (default 3n+10).")
@click.option(
    "--control-mode",
    help="Also convert to this controller (e.g. pd_joint_delta_pos) with ManiSkill's "
    "replay_trajectory.",
)
@click.option("--overwrite", is_flag=True, help="Replace existing files.")
def demos_generate(
    env_id: str,
    num_demos: int,
    out: Path,
    start_seed: int,
    max_attempts: int | None,
    control_mode: str | None,
    overwrite: bool,
) -> None:
    """Generate demos offline with ManiSkill's motion-planning solutions (CPU simulator).

    One demo per reset seed; a seed whose plan fails is reported and the next one is tried.
    """
    from bidirpen_ray.demos.motion_planning import DemoGenerationError, generate_demos
    from bidirpen_ray.envs.maniskill_extra import ManiSkillNotInstalledError, require_maniskill
    from bidirpen_ray.envs.vulkan import VulkanUnavailableError

    try:
        require_maniskill(f"generating demos of {env_id}")
    except ManiSkillNotInstalledError as err:
        raise user_error(str(err)) from None
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} demos · {task.fields[failed]} failed plans"),
        TimeElapsedColumn(),
        console=console,
    ) as progress:
        task = progress.add_task(f"planning {env_id}", total=num_demos, failed=0)

        def on_attempt(seed: int, stored: bool, count: int) -> None:
            failed = progress.tasks[task].fields["failed"] + (0 if stored else 1)
            progress.update(task, completed=count, failed=failed)

        try:
            report = generate_demos(
                env_id,
                num_demos,
                out,
                start_seed=start_seed,
                max_attempts=max_attempts,
                control_mode=control_mode,
                overwrite=overwrite,
                on_attempt=on_attempt,
            )
        except (ValueError, DemoGenerationError, VulkanUnavailableError) as err:
            raise user_error(str(err)) from None
    stdout.print(
        f"{len(report.saved_seeds)} demos of {env_id} -> {report.h5_path} "
        f"({report.plan_success_rate:.0%} of {report.attempts} plans succeeded, "
        f"{report.demos_per_minute:.1f} demos/min)"
    )
    if report.failed_seeds:
        reasons = ", ".join(f"{s}: {r}" for s, r in sorted(report.failed_seeds.items()))
        stdout.print(f"failed seeds (not stored): {reasons}")
    if report.converted_path is not None:
        stdout.print(
            f"converted to {control_mode}: {report.converted_count} demos -> "
            f"{report.converted_path} ({report.conversion_seconds:.1f} s)"
        )


@demos.command("info")
@click.argument("file", type=click.Path(path_type=Path))
def demos_info(file: Path) -> None:
    """Summarise a demo file (ours or a ManiSkill dataset)."""
    from bidirpen_ray.demos.maniskill_format import DemoFileError, load_demos

    try:
        summary = load_demos(file, require_env_states=False).summary()
    except DemoFileError as err:
        raise user_error(str(err)) from None
    table = Table(title=f"Demos: {file}", show_header=False)
    for key, value in summary.items():
        if key == "seeds":
            value = ", ".join(map(str, value)) if len(value) <= 20 else f"{len(value)} seeds"
        table.add_row(key, str(value))
    stdout.print(table)
