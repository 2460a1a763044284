"""``bidirpen config``: print a resolved experiment config, validate config files."""

from __future__ import annotations

from pathlib import Path

import click
from rich.markup import escape

from bidirpen_ray.cli.common import CONFIG_HELP, SET_HELP, console, load_experiment
from bidirpen_ray.config import ConfigError, config_to_yaml, load_config


@click.group("config")
def config() -> None:
    """Inspect and validate experiment configs."""


@config.command("show")
@click.option("--config", "config_path", type=click.Path(path_type=Path), help=CONFIG_HELP)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help=SET_HELP)
def config_show(config_path: Path | None, overrides: tuple[str, ...]) -> None:
    """Print the fully resolved config (bases merged, overrides applied) as YAML."""
    exp = load_experiment(config_path, overrides, [])
    click.echo(config_to_yaml(exp), nl=False)


@config.command("validate")
@click.argument("files", nargs=-1, required=True, type=click.Path(path_type=Path))
def config_validate(files: tuple[Path, ...]) -> None:
    """Validate config files; exit 2 if any is invalid."""
    failed = 0
    for path in files:
        try:
            exp = load_config(path)
        except ConfigError as err:
            failed += 1
            console.print(f"[red]✗[/] {escape(str(err))}", highlight=False, soft_wrap=True)
        else:
            note = escape(f"{path}{_extra_note(exp.env.name)}")
            console.print(f"[green]✓[/] {note}", highlight=False, soft_wrap=True)
    if failed:
        raise click.exceptions.Exit(2)


def _extra_note(env_name: str) -> str:
    """For ``config validate``: a note when a valid config's ManiSkill task cannot run here."""
    from bidirpen_ray.envs.maniskill_extra import maniskill_installed
    from bidirpen_ray.envs.registry import get_entry
    from bidirpen_ray.envs.vulkan import INSTALL_COMMAND

    if get_entry(env_name).family != "maniskill" or maniskill_installed():
        return ""
    return (
        f" (valid; running {env_name} needs the [maniskill] extra, not installed here: "
        f"`{INSTALL_COMMAND}`)"
    )
