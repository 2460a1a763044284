"""``bidirpen envs``: the registered tasks and their deviation features."""

from __future__ import annotations

import click
from rich.table import Table

from bidirpen_ray.cli.common import stdout


@click.command("envs")
def envs() -> None:
    """List the registered tasks and, for ManiSkill tasks, their deviation features.

    Any other ManiSkill3 task id also works as env.name (generic features tcp_pos, qpos).
    """
    from bidirpen_ray.envs.maniskill import DEFAULT_DEVIATION_FEATURES, feature_table
    from bidirpen_ray.envs.maniskill_extra import maniskill_installed
    from bidirpen_ray.envs.registry import ENV_REGISTRY
    from bidirpen_ray.envs.vulkan import INSTALL_COMMAND

    table = Table(title="Registered tasks")
    table.add_column("name")
    table.add_column("family")
    table.add_column("description")
    table.add_column("deviation features (default first)")
    for entry in ENV_REGISTRY.values():
        features = ""
        if entry.family == "maniskill":
            default = DEFAULT_DEVIATION_FEATURES.get(entry.name, ("tcp_pos",))
            rest = [f for f in feature_table(entry.name) if f not in default]
            features = f"{', '.join(default)} | {', '.join(rest)}"
        table.add_row(entry.name, entry.family, entry.description, features)
    stdout.print(table)
    if not maniskill_installed():
        stdout.print(
            "The maniskill tasks need the [maniskill] extra (mani-skill, sapien), which is not "
            f"installed here: `{INSTALL_COMMAND}` installs it.",
            markup=False,
            highlight=False,
        )
