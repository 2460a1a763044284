"""The experiment commands: ``tune``, ``ablate``, ``report`` and ``quickstart`` (both jobs)."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from bidirpen_ray.cli.common import check_tracking, stdout, user_error
from bidirpen_ray.cli.tune_jobs import (
    job_options,
    load_job_config,
    mlflow_hint,
    print_trials,
    run_job,
)


@click.command("tune")
@job_options
@click.option("--best-out", type=click.Path(path_type=Path), help="Where to write the best YAML.")
def tune_command(
    config: Path | None,
    overrides: tuple[str, ...],
    resume: bool,
    auto_resume: bool,
    tracking_uri: str | None,
    no_tracking: bool,
    best_out: Path | None,
) -> None:
    """Search penalty weights with Ray Tune + Optuna (seeded TPE), ASHA, retries, resume.

    The search space is the config's `tune.search_space` (dotted fields -> distributions); the best
    trial's experiment is written as a YAML that `bidirpen train --config` runs as is.
    """
    exp = load_job_config(config, overrides, tracking_uri, no_tracking)
    if not exp.tune.search_space:
        raise user_error(
            f"config error in {config or '<defaults>'}: tune.search_space is empty; "
            "declare at least one field, e.g. "
            "penalty.rho: {type: loguniform, low: 0.001, high: 0.1}"
        )
    result = run_job(exp, "tune", resume, auto_resume, config, best_out)
    print_trials(result)
    if exp.tune.objectives:
        names = [o.metric for o in exp.tune.objectives]
        stdout.print(f"Pareto front on {names} ({len(result.pareto)} trials):")
        for t in result.pareto:
            stdout.print(f"  {t.params}: " + ", ".join(f"{m} {t.last[m]:.4f}" for m in names))
    if result.best_config_path is not None:
        stdout.print(f"best weights {result.best_params} -> {result.best_config_path}")
    mlflow_hint(exp)


@click.command("ablate")
@job_options
@click.option(
    "--continue-from",
    "continue_from",
    multiple=True,
    type=click.Path(path_type=Path),
    metavar="DIR",
    help="Start each trial from the newest checkpoint of the same algorithm, variant and seed "
    "in this earlier ablation folder (<tune.storage_path>/ablation-<name>; repeatable): a "
    "finished job given a larger stop.env_steps. Only stop, evaluation, tune, ablation, tracking "
    "and name may differ from it.",
)
def ablate_command(
    config: Path | None,
    overrides: tuple[str, ...],
    resume: bool,
    auto_resume: bool,
    tracking_uri: str | None,
    no_tracking: bool,
    continue_from: tuple[Path, ...],
) -> None:
    """Run algorithms x {baseline, penalty, bidirectional, penalty_bidirectional} x seeds.

    One Tune experiment (`ablation` section); every trial ends with the protocol's evaluation.
    Then prints Table I (from MLflow, as `bidirpen report` does).
    """
    exp = load_job_config(config, overrides, tracking_uri, no_tracking)
    result = run_job(exp, "ablation", resume, auto_resume, config, continue_from=continue_from)
    print_trials(result)
    if exp.tracking.enabled:
        _print_report(exp.tracking.tracking_uri, exp.tracking.experiment_name, exp.name, None)
    mlflow_hint(exp)


@click.command("report")
@click.option("--experiment", "name", required=True, help="Ablation name (the config's name).")
@click.option("--tracking-uri", default="sqlite:///mlflow.db", show_default=True)
@click.option("--mlflow-experiment", default="bidirpen", show_default=True)
@click.option("--out", type=click.Path(path_type=Path), help="Folder (default reports/NAME).")
def report_command(name: str, tracking_uri: str, mlflow_experiment: str, out: Path | None) -> None:
    """Regenerate Table I, heatmaps (Fig. 8-12), learning curves and a summary from MLflow."""
    check_tracking(tracking_uri, create=False)
    _print_report(tracking_uri, mlflow_experiment, name, out)


@click.command("quickstart")
@job_options
def quickstart_command(
    config: Path | None,
    overrides: tuple[str, ...],
    resume: bool,
    auto_resume: bool,
    tracking_uri: str | None,
    no_tracking: bool,
) -> None:
    """The main job: a small ablation (Table I) then a small penalty-weight search.

    Defaults to tune_configs/quickstart.yaml; prints Table I, the best weights and how to open
    the MLflow UI.
    """
    path = config or Path("tune_configs/quickstart.yaml")
    exp = load_job_config(path, overrides, tracking_uri, no_tracking)
    ablation = run_job(exp, "ablation", resume, auto_resume, path)
    print_trials(ablation)
    if exp.tracking.enabled:
        _print_report(exp.tracking.tracking_uri, exp.tracking.experiment_name, exp.name, None)
    if exp.tune.search_space:
        # --resume continues the search if it had started (it runs after the ablation).
        tuned = run_job(exp, "tune", False, resume or auto_resume, path)
        print_trials(tuned)
        if tuned.best_config_path is not None:
            stdout.print(f"best weights {tuned.best_params} -> {tuned.best_config_path}")
    mlflow_hint(exp)


def _print_report(uri: str, experiment_name: str, name: str, out: Path | None) -> None:
    """Build the ablation's report from MLflow into ``out`` (default reports/NAME); print
    Table I and where the files went."""
    from bidirpen_ray.tracking.report import (
        VARIANT_TITLES,
        ReportError,
        build_report,
        table_rows,
    )

    out_dir = out or Path("reports") / name
    try:
        report = build_report(uri, experiment_name, name, out_dir)
    except ReportError as err:
        raise user_error(str(err)) from None
    table = Table(title=f"Table I — {name} (success rate, mean [95% bootstrap CI], n seeds)")
    table.add_column("Algorithm")
    for title in VARIANT_TITLES.values():
        table.add_column(title)
    for row in table_rows(report.table, decimals=0):
        table.add_row(*row)
    stdout.print(table)
    stdout.print(
        f"report: {', '.join(str(p) for p in report.files)} (also in MLflow run "
        f"{report.parent_run_id}, artifacts/report)"
    )
