"""``bidirpen``: train agents with bidirectional penalties; inspect configs and tasks.

The CLI owns the terminal (progress bar, tables); library code only logs. User errors (bad config,
unknown names) print one message and exit with status 2, without a traceback.

One module per command group: :mod:`~bidirpen_ray.cli.train`, :mod:`~bidirpen_ray.cli.experiments`
(tune, ablate, report, quickstart; their shared job steps in :mod:`~bidirpen_ray.cli.tune_jobs`),
:mod:`~bidirpen_ray.cli.config_cmds`, :mod:`~bidirpen_ray.cli.envs`,
:mod:`~bidirpen_ray.cli.demos`, :mod:`~bidirpen_ray.cli.cluster` (with
:mod:`~bidirpen_ray.cli.slurm`) and :mod:`~bidirpen_ray.cli.ray_jobs` (submit, jobs); the live
progress bars in :mod:`~bidirpen_ray.cli.progress`, and what all of them share (consoles, log
levels, user errors) in :mod:`~bidirpen_ray.cli.common`. :func:`main` is the root group, the
``bidirpen`` entry point; ``python -m bidirpen_ray.cli`` runs it too.
"""

from __future__ import annotations

import click

from bidirpen_ray.cli import (
    cluster,
    config_cmds,
    demos,
    envs,
    experiments,
    ray_jobs,
    train,
)
from bidirpen_ray.cli.common import setup_logging

__all__ = ["main"]


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.option("-v", "--verbose", is_flag=True, help="Show INFO logs (Ray, RLlib, this package).")
def main(verbose: bool) -> None:
    """Reinforcement learning with bidirectional penalties and curriculum resets on Ray RLlib.

    Every command reads an experiment YAML (`--config`, with `base:` inheritance) and accepts
    `--set key=value` overrides; the file is validated completely before anything runs.
    """
    setup_logging(verbose)


# The submodules stay the package's attributes (``bidirpen_ray.cli.train`` is the module, for
# imports and patches); their commands are added to the root group here.
for _command in (
    train.train,
    experiments.tune_command,
    experiments.ablate_command,
    experiments.report_command,
    experiments.quickstart_command,
    cluster.cluster,
    ray_jobs.submit_command,
    ray_jobs.jobs_group,
    demos.demos,
    config_cmds.config,
    envs.envs,
):
    main.add_command(_command)
