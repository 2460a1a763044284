"""What every ``bidirpen`` command shares: the terminal, the log levels and the user errors.

The CLI owns the terminal: :data:`console` (stderr: progress, status lines, errors) and
:data:`stdout` (tables and results); library code only logs. A user error (bad config, unknown
name, unreachable store) is one message on stderr and exit status 2, without a traceback:
:func:`user_error` makes that exit, and the checks below raise it before anything starts.
"""

from __future__ import annotations

import importlib
import logging
import os
from pathlib import Path

import click
from rich.console import Console
from rich.logging import RichHandler
from rich.markup import escape

from bidirpen_ray.config import VARIANTS, ConfigError, ExperimentConfig, load_config

console = Console(stderr=True)
stdout = Console()

CONFIG_HELP = "Experiment YAML (see tune_configs/); defaults are used without one."
SET_HELP = "Override one field, e.g. --set penalty.omega_f=0.7 (repeatable; value parsed as YAML)."

#: Levels of the libraries' own loggers without ``--verbose`` (start-up banners, schema
#: migrations, per-trial lines are noise then). Log levels are the CLI's choice alone.
QUIET_LEVELS: dict[str, int] = {
    "ray": logging.ERROR,
    "ray.rllib": logging.ERROR,
    "ray.tune": logging.ERROR,
    "mlflow": logging.WARNING,
    "alembic": logging.WARNING,
    "optuna": logging.WARNING,
}


def setup_logging(verbose: bool) -> None:
    """Log through rich on stderr: INFO with ``--verbose``, else WARNING and quiet libraries."""
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(message)s",
        handlers=[RichHandler(console=console, show_path=False)],
    )
    # Ray prints its own start-up banners to the terminal; keep them for --verbose.
    if not verbose:
        os.environ.setdefault("RAY_DEDUP_LOGS", "1")
        quiet_libraries()


def quiet_libraries(*modules: str) -> None:
    """Without ``--verbose``, set :data:`QUIET_LEVELS`, after importing ``modules`` (the libraries
    the command is about to use): Ray, MLflow and Optuna each reset their logger at import."""
    if logging.getLogger().isEnabledFor(logging.INFO):
        return  # --verbose
    for module in modules:
        importlib.import_module(module)
    for name, level in QUIET_LEVELS.items():
        logging.getLogger(name).setLevel(level)


def print_error(message: str) -> None:
    """``error: MESSAGE`` on stderr, the message printed literally (no rich markup)."""
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)


def user_error(message: str) -> click.exceptions.Exit:
    """Print ``message`` as an error; the exit (status 2) for the caller to raise."""
    print_error(message)
    return click.exceptions.Exit(2)


def load_experiment(
    config: Path | None, overrides: tuple[str, ...], extra: list[str]
) -> ExperimentConfig:
    """The validated experiment of ``config`` with ``extra`` then ``overrides`` applied."""
    try:
        return load_config(config, [*extra, *overrides])
    except ConfigError as err:
        raise user_error(str(err)) from None


def check_tracking(uri: str, *, create: bool) -> None:
    """The tracking store answers (or exists, for a read-only command) before anything starts."""
    from bidirpen_ray.tracking.store_check import TrackingStoreError, check_tracking_store

    try:
        check_tracking_store(uri, create=create)
    except TrackingStoreError as err:
        raise user_error(str(err)) from None


def require_installed(exp: ExperimentConfig) -> None:
    """A ManiSkill task without the ``[maniskill]`` extra is a user error before anything runs
    (the default set-up installs only what the grid maze needs; docs/usage/maniskill-demos.md,
    "Installing ManiSkill3")."""
    from bidirpen_ray.envs.maniskill_extra import ManiSkillNotInstalledError
    from bidirpen_ray.envs.registry import require_installed as require_env_installed

    try:
        require_env_installed(exp.env.name)
    except ManiSkillNotInstalledError as err:
        raise user_error(str(err)) from None


def flag_overrides(
    algo: str | None,
    variant: str | None,
    env_name: str | None,
    seed: int | None,
    env_steps: int | None,
    tracking_uri: str | None,
    no_tracking: bool,
) -> list[str]:
    """Convenience flags as ``--set`` strings, so they go through the same validation."""
    extra: list[str] = []
    if algo is not None:
        extra.append(f"algorithm.name={algo}")
    if variant is not None:
        penalty_on, bidirectional_on = VARIANTS[variant]
        extra += [f"penalty.enabled={penalty_on}", f"curriculum.bidirectional={bidirectional_on}"]
    if env_name is not None:
        extra.append(f"env.name={env_name}")
    if seed is not None:
        extra.append(f"seed={seed}")
    if env_steps is not None:
        extra.append(f"stop.env_steps={env_steps}")
    if tracking_uri is not None:
        extra.append(f"tracking.tracking_uri={tracking_uri}")
    if no_tracking:
        extra.append("tracking.enabled=false")
    return extra
