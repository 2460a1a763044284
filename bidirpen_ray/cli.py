"""``bidirpen``: train agents with bidirectional penalties; inspect configs and tasks.

The CLI owns the terminal (progress bar, tables); library code only logs. User errors (bad config,
unknown names) print one message and exit with status 2, without a traceback.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
from rich.console import Console
from rich.logging import RichHandler
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from bidirpen_ray import metrics
from bidirpen_ray.config import (
    ALGORITHM_NAMES,
    VARIANTS,
    ConfigError,
    ExperimentConfig,
    config_to_yaml,
    load_config,
)

if TYPE_CHECKING:
    from bidirpen_ray.training import TrainingRun

console = Console(stderr=True)
stdout = Console()
logger = logging.getLogger("bidirpen_ray")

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


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(message)s",
        handlers=[RichHandler(console=console, show_path=False)],
    )
    # Ray prints its own start-up banners to the terminal; keep them for --verbose.
    if not verbose:
        os.environ.setdefault("RAY_DEDUP_LOGS", "1")
        _quiet_libraries()


def _quiet_libraries(*modules: str) -> None:
    """Without ``--verbose``, set :data:`QUIET_LEVELS`, after importing ``modules`` (the libraries
    the command is about to use): Ray, MLflow and Optuna each reset their logger at import."""
    if logging.getLogger().isEnabledFor(logging.INFO):
        return  # --verbose
    for module in modules:
        importlib.import_module(module)
    for name, level in QUIET_LEVELS.items():
        logging.getLogger(name).setLevel(level)


def _user_error(message: str) -> click.exceptions.Exit:
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return click.exceptions.Exit(2)


def _load(config: Path | None, overrides: tuple[str, ...], extra: list[str]) -> ExperimentConfig:
    try:
        return load_config(config, [*extra, *overrides])
    except ConfigError as err:
        raise _user_error(str(err)) from None


def _check_tracking(uri: str, *, create: bool) -> None:
    """The tracking store answers (or exists, for a read-only command) before anything starts."""
    from bidirpen_ray.tracking.store_check import TrackingStoreError, check_tracking_store

    try:
        check_tracking_store(uri, create=create)
    except TrackingStoreError as err:
        raise _user_error(str(err)) from None


def _require_installed(exp: ExperimentConfig) -> None:
    """A ManiSkill task without the ``[maniskill]`` extra is a user error before anything runs
    (the default set-up installs only what the grid maze needs; README "ManiSkill3 tasks")."""
    from bidirpen_ray.envs.maniskill_extra import ManiSkillNotInstalledError
    from bidirpen_ray.envs.registry import require_installed

    try:
        require_installed(exp.env.name)
    except ManiSkillNotInstalledError as err:
        raise _user_error(str(err)) from None


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.option("-v", "--verbose", is_flag=True, help="Show INFO logs (Ray, RLlib, this package).")
def main(verbose: bool) -> None:
    """Reinforcement learning with bidirectional penalties and curriculum resets on Ray RLlib.

    Every command reads an experiment YAML (`--config`, with `base:` inheritance) and accepts
    `--set key=value` overrides; the file is validated completely before anything runs.
    """
    _setup_logging(verbose)


@main.command()
@click.option("--config", "config", type=click.Path(path_type=Path), help=CONFIG_HELP)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help=SET_HELP)
@click.option("--algo", type=click.Choice(ALGORITHM_NAMES), help="Algorithm (algorithm.name).")
@click.option(
    "--variant",
    type=click.Choice(list(VARIANTS)),
    help="Table I configuration: sets penalty.enabled and curriculum.bidirectional.",
)
@click.option(
    "--env",
    "env_name",
    metavar="NAME",
    help="Task (env.name): a name `bidirpen envs` lists, or any ManiSkill3 task id.",
)
@click.option("--seed", type=int, help="Experiment seed.")
@click.option("--env-steps", type=int, help="Stop after this many sampled env steps.")
@click.option("--tracking-uri", help="MLflow tracking URI (default: sqlite:///mlflow.db here).")
@click.option("--no-tracking", is_flag=True, help="Do not record the run in MLflow.")
def train(
    config: Path | None,
    overrides: tuple[str, ...],
    algo: str | None,
    variant: str | None,
    env_name: str | None,
    seed: int | None,
    env_steps: int | None,
    tracking_uri: str | None,
    no_tracking: bool,
) -> None:
    """Train one agent, then evaluate it by the protocol and print its success rate.

    Evaluation: `evaluation.episodes` (default 100) episodes from the task's ordinary initial
    distribution, deterministic policy, success counted at the episode's end.
    """
    extra = _flag_overrides(algo, variant, env_name, seed, env_steps, tracking_uri, no_tracking)
    exp = _load(config, overrides, extra)
    _require_installed(exp)
    if exp.tracking.enabled:
        _check_tracking(exp.tracking.tracking_uri, create=True)

    from bidirpen_ray.cli_progress import TrainProgress
    from bidirpen_ray.training import (
        IterationReport,
        TrainingRun,
        progress_step,
        samples_env_steps,
    )

    _quiet_libraries(*(["mlflow"] if exp.tracking.enabled else []))
    run = TrainingRun(exp)
    _preflight(run)
    if samples_env_steps(exp):
        total, unit = exp.stop.env_steps, "env steps"
    else:  # plain DP: validation requires stop.iterations
        total, unit = exp.stop.iterations or 0, "iterations"
    console.print(
        f"[bold]train[/] {exp.algorithm.name} · {exp.variant} · {exp.env.name} · seed {exp.seed}"
        f" · {total:,} {unit}"
    )
    with (
        _tracking(exp) as recorder,
        TrainProgress(console, total, unit.split()[-1]) as progress,
    ):

        def on_iteration(report: IterationReport) -> None:
            step = progress_step(exp, report)
            progress.update(report, step)
            if recorder is not None:
                recorder.log_metrics(report.metrics, step=step)

        result = run.train(on_iteration)
        if recorder is not None:
            last_step = progress_step(exp, result.history[-1]) if result.history else 0
            recorder.log_metrics(result.evaluation.as_metrics(), step=last_step)

    _print_learning_progress(result.history)
    ev = result.evaluation
    table = Table(title="Evaluation (deterministic policy, ordinary initial distribution)")
    for name in ("algorithm", "variant", "env", "episodes", "success rate", "return", "length"):
        table.add_column(name)
    table.add_row(
        exp.algorithm.name,
        exp.variant,
        exp.env.name,
        str(ev.episodes),
        f"{ev.success_rate:.2%}",
        f"{ev.return_mean:.3f}",
        f"{ev.episode_length_mean:.1f}",
    )
    stdout.print(table)
    stdout.print(
        f"success rate {ev.success_rate:.4f} over {ev.episodes} evaluation episodes, "
        f"mean return {ev.return_mean:.4f} ({result.wall_seconds:.0f} s)"
    )


def _flag_overrides(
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


def _preflight(run: TrainingRun) -> None:
    """The run's preparation step (its demos, once) and one build of its training env, before Ray
    starts, so a missing demo file or an env / penalty mismatch is a user error."""
    from bidirpen_ray.config.demos import needs_demos
    from bidirpen_ray.demos.motion_planning import DemoGenerationError

    exp = run.exp
    spinner = (
        console.status(f"preparing {exp.env.name} demos")
        if needs_demos(exp)
        else contextlib.nullcontext()
    )
    try:
        with spinner:
            run.prepare(check_env=True)
    except (ValueError, DemoGenerationError) as err:
        raise _user_error(f"config error: {err}") from None
    except RuntimeError as err:
        if "Vulkan" in str(err):
            raise _user_error(str(err)) from None
        raise


class _NoTracking:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def _tracking(exp: ExperimentConfig) -> Any:
    if not exp.tracking.enabled:
        return _NoTracking()
    from bidirpen_ray.tracking.mlflow_run import recorded_run

    return recorded_run(exp)


def _print_learning_progress(history: list[Any]) -> None:
    if not history:
        return
    table = Table(title="Learning progress (training episodes, last 100)")
    pointer_key = metrics.curriculum_key(metrics.REVERSE_MEAN_RELATIVE_POINTER)
    curriculum = pointer_key in history[-1].metrics
    names = ["iteration", "env steps", "return", "success rate", "seconds"]
    if curriculum:
        names += ["mean t_i/T_i", "demos solved"]
    for name in names:
        table.add_column(name, justify="right")
    # At most ~12 rows: every k-th iteration plus the last one.
    stride = max(1, len(history) // 12)
    rows = history[::stride]
    if rows[-1] is not history[-1]:
        rows.append(history[-1])
    for report in rows:
        table.add_row(
            str(report.iteration),
            f"{report.env_steps:,}",
            f"{report.episode_return_mean:.3f}",
            f"{report.success_rate:.2f}",
            f"{report.seconds:.1f}",
            *(
                [
                    f"{report.metrics.get(pointer_key, float('nan')):.3f}",
                    f"{report.metrics.get(_SOLVED_KEY, float('nan')):.2f}",
                ]
                if curriculum
                else []
            ),
        )
    stdout.print(table)


_SOLVED_KEY = metrics.curriculum_key(metrics.REVERSE_SOLVED_FRACTION)


def _load_job_config(
    config: Path | None, overrides: tuple[str, ...], tracking_uri: str | None, no_tracking: bool
) -> ExperimentConfig:
    extra = _flag_overrides(None, None, None, None, None, tracking_uri, no_tracking)
    exp = _load(config, overrides, extra)
    _require_installed(exp)
    if exp.tracking.enabled:
        _check_tracking(exp.tracking.tracking_uri, create=True)
    from bidirpen_ray.tune.search_space import check_search_space

    try:
        check_search_space(exp, str(config) if config else "<defaults>")
    except ConfigError as err:
        raise _user_error(str(err)) from None
    return exp


def _job_options(func: Any) -> Any:
    for option in reversed(
        [
            click.option("--config", "config", type=click.Path(path_type=Path), help=CONFIG_HELP),
            click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help=SET_HELP),
            click.option(
                "--resume", is_flag=True, help="Continue the interrupted job (Tuner.restore)."
            ),
            click.option(
                "--auto-resume",
                is_flag=True,
                help="Continue the job if its storage holds one, else start it (batch scripts).",
            ),
            click.option(
                "--tracking-uri", help="MLflow tracking URI (default: sqlite:///mlflow.db)."
            ),
            click.option("--no-tracking", is_flag=True, help="Do not record in MLflow."),
        ]
    ):
        func = option(func)
    return func


def _run_job(
    exp: ExperimentConfig,
    job: str,
    resume: bool,
    auto_resume: bool,
    config: Path | None,
    best_out: Path | None = None,
    continue_from: tuple[Path, ...] = (),
) -> Any:
    from bidirpen_ray.cli_progress import TrialProgress
    from bidirpen_ray.demos.motion_planning import DemoGenerationError
    from bidirpen_ray.tracking.tune_runs import TrackingOutageError
    from bidirpen_ray.training import ensure_ray
    from bidirpen_ray.tune.preemption import PREEMPTED_EXIT
    from bidirpen_ray.tune.runner import (
        ResumeStoreError,
        can_resume,
        check_resume_store,
        experiment_path,
        run_job,
    )

    if job == "ablation":
        ab = exp.ablation
        total = len(ab.algorithms) * len(ab.variants) * len(ab.seeds)
    else:
        total = exp.tune.num_samples
    if auto_resume and not resume:
        resume = can_resume(exp, job)  # type: ignore[arg-type]
        logger.info("--auto-resume: %s", "resuming" if resume else "nothing to resume, starting")
    elif resume and not can_resume(exp, job):  # type: ignore[arg-type]
        saved = experiment_path(exp, job)  # type: ignore[arg-type]
        raise _user_error(
            f"nothing to resume at {saved}: no Tune experiment state there (same --config, --set "
            "name=... and tune.storage_path as the run to continue?)"
        )
    if resume:
        try:
            check_resume_store(exp, job)  # type: ignore[arg-type]
        except ResumeStoreError as err:
            raise _user_error(str(err)) from None
    if continue_from:
        _check_continuation(exp, job, resume, continue_from)
    _quiet_libraries(
        "ray.rllib", "ray.tune", "optuna", *(["mlflow"] if exp.tracking.enabled else [])
    )
    ensure_ray()
    try:
        result = run_job(
            exp,
            job,  # type: ignore[arg-type]
            resume=resume,
            best_config_out=best_out,
            progress=None if resume else TrialProgress(total, f"{job} {exp.name}"),
            continue_from=continue_from,
        )
    except (ValueError, DemoGenerationError) as err:
        raise _user_error(str(err)) from None
    except TrackingOutageError as err:
        console.print(f"[bold red]error:[/] {escape(str(err))}", highlight=False, soft_wrap=True)
        raise click.exceptions.Exit(1) from None
    if result.interrupted:
        command = "tune" if job == "tune" else "ablate"
        where = f" --config {config}" if config else ""
        saved = experiment_path(exp, job)  # type: ignore[arg-type]
        click.echo(
            f"{job} {exp.name} stopped by a signal; its state is saved in {saved}. "
            f"Continue it with: bidirpen {command}{where} --resume (same --set options)",
            err=True,
        )
        raise click.exceptions.Exit(PREEMPTED_EXIT)
    return result


def _check_continuation(
    exp: ExperimentConfig, job: str, resume: bool, folders: tuple[Path, ...]
) -> None:
    """``--continue-from`` checked before Ray starts (``tune/continuation.py``): a new job's
    trials must each match a trial of the folders; a resumed job goes on from its own record."""
    from bidirpen_ray.config.demos import with_absolute_demo_paths
    from bidirpen_ray.tune.continuation import (
        ContinuationError,
        continuation_sources,
        read_sources,
    )
    from bidirpen_ray.tune.runner import experiment_path

    try:
        if resume:
            started = read_sources(experiment_path(exp, job))  # type: ignore[arg-type]
            if not started:
                raise ContinuationError(
                    f"--continue-from: the job {exp.name} being resumed did not start from "
                    "another job's trials; resume it without --continue-from"
                )
            logger.info("resuming: the trials go on from their own checkpoints")
            return
        continuation_sources(with_absolute_demo_paths(exp), folders)
    except ContinuationError as err:
        raise _user_error(str(err)) from None


def _print_trials(result: Any) -> None:
    table = Table(title=f"{result.job} {result.name}: trials")
    for name in ("params", "status", "score", "evaluated"):
        table.add_column(name)
    for t in result.trials:
        score = "-" if t.score is None else f"{float(t.score):.3f}"
        table.add_row(str(t.params), t.status, score, "yes" if t.evaluated else "no (stopped)")
    stdout.print(table)


def _mlflow_hint(exp: ExperimentConfig) -> None:
    uri = exp.tracking.tracking_uri
    if exp.tracking.enabled and uri.startswith("sqlite"):
        stdout.print(
            f"MLflow: .venv/bin/mlflow ui --backend-store-uri {uri} (then http://127.0.0.1:5000)"
        )


@main.command("tune")
@_job_options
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
    exp = _load_job_config(config, overrides, tracking_uri, no_tracking)
    if not exp.tune.search_space:
        raise _user_error(
            f"config error in {config or '<defaults>'}: tune.search_space is empty; "
            "declare at least one field, e.g. "
            "penalty.rho: {type: loguniform, low: 0.001, high: 0.1}"
        )
    result = _run_job(exp, "tune", resume, auto_resume, config, best_out)
    _print_trials(result)
    if exp.tune.objectives:
        names = [o.metric for o in exp.tune.objectives]
        stdout.print(f"Pareto front on {names} ({len(result.pareto)} trials):")
        for t in result.pareto:
            stdout.print(f"  {t.params}: " + ", ".join(f"{m} {t.last[m]:.4f}" for m in names))
    if result.best_config_path is not None:
        stdout.print(f"best weights {result.best_params} -> {result.best_config_path}")
    _mlflow_hint(exp)


@main.command("ablate")
@_job_options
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
    exp = _load_job_config(config, overrides, tracking_uri, no_tracking)
    result = _run_job(exp, "ablation", resume, auto_resume, config, continue_from=continue_from)
    _print_trials(result)
    if exp.tracking.enabled:
        _print_report(exp.tracking.tracking_uri, exp.tracking.experiment_name, exp.name, None)
    _mlflow_hint(exp)


def _print_report(uri: str, experiment_name: str, name: str, out: Path | None) -> None:
    from bidirpen_ray.tracking.report import ReportError, build_report

    out_dir = out or Path("reports") / name
    try:
        report = build_report(uri, experiment_name, name, out_dir)
    except ReportError as err:
        raise _user_error(str(err)) from None
    table = Table(title=f"Table I — {name} (success rate, mean [95% bootstrap CI], n seeds)")
    from bidirpen_ray.tracking.report import VARIANT_TITLES, table_rows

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


@main.command("report")
@click.option("--experiment", "name", required=True, help="Ablation name (the config's name).")
@click.option("--tracking-uri", default="sqlite:///mlflow.db", show_default=True)
@click.option("--mlflow-experiment", default="bidirpen", show_default=True)
@click.option("--out", type=click.Path(path_type=Path), help="Folder (default reports/NAME).")
def report_command(name: str, tracking_uri: str, mlflow_experiment: str, out: Path | None) -> None:
    """Regenerate Table I, heatmaps (Fig. 8-12), learning curves and a summary from MLflow."""
    _check_tracking(tracking_uri, create=False)
    _print_report(tracking_uri, mlflow_experiment, name, out)


@main.command("quickstart")
@_job_options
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
    exp = _load_job_config(path, overrides, tracking_uri, no_tracking)
    ablation = _run_job(exp, "ablation", resume, auto_resume, path)
    _print_trials(ablation)
    if exp.tracking.enabled:
        _print_report(exp.tracking.tracking_uri, exp.tracking.experiment_name, exp.name, None)
    if exp.tune.search_space:
        # --resume continues the search if it had started (it runs after the ablation).
        tuned = _run_job(exp, "tune", False, resume or auto_resume, path)
        _print_trials(tuned)
        if tuned.best_config_path is not None:
            stdout.print(f"best weights {tuned.best_params} -> {tuned.best_config_path}")
    _mlflow_hint(exp)


CLUSTER_STATE_HELP = "Where the local cluster's state (ports, PIDs, logs) is kept."
_state_dir_option = click.option(
    "--state-dir",
    type=click.Path(path_type=Path),
    default=Path(".bidirpen/cluster"),
    show_default=True,
    help=CLUSTER_STATE_HELP,
)


@main.group()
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
        raise _user_error(str(err)) from None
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
        raise _user_error(str(err)) from None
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
        raise _user_error(str(err)) from None
    nodes = node_ids(state.dashboard_url)
    if as_json:
        click.echo(json.dumps({"dashboard_url": state.dashboard_url, "nodes": nodes}))
        return
    stdout.print(f"GCS {state.gcs_address}, Jobs API {state.dashboard_url}")
    for index in range(len(state.pids)):
        stdout.print(f"  node {index}: {nodes.get(index, 'not alive')}")


@cluster.command("sbatch", context_settings={"ignore_unknown_options": True})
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
    cluster across the allocation; submit it with `sbatch`. See cluster/README.md."""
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
            exp = _load(Path(command[command.index("--config") + 1]), (), [])
            grace = exp.tune.preempt_grace_s
        script = render(spec, grace)
    except SbatchError as err:
        raise _user_error(f"bidirpen cluster sbatch: {err}") from None
    try:
        # Slurm opens --output before the script runs: its folder must exist at submission.
        (shared / "logs").mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as err:
        raise _user_error(f"bidirpen cluster sbatch: --shared {shared}: {err.strerror}") from None
    if out is None:
        click.echo(script, nl=False)
    else:
        out.write_text(script)
        out.chmod(0o700)
        stdout.print(f"wrote {out}; submit it with: sbatch {out}")


@cluster.command("record", hidden=True)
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


@cluster.command("wait", hidden=True)
@click.option("--address", required=True, help="GCS address HOST:PORT.")
@click.option("--nodes", "count", type=click.IntRange(min=1), required=True)
@click.option("--timeout", type=float, default=180.0, show_default=True)
def cluster_wait(address: str, count: int, timeout: float) -> None:
    """Wait until COUNT nodes of the cluster at ADDRESS are alive (called by the batch script)."""
    from bidirpen_ray.cluster.nodes import wait_for_nodes

    try:
        alive = wait_for_nodes(address, count, timeout)
    except ValueError as err:
        raise _user_error(str(err)) from None
    if alive < count:
        raise _user_error(f"only {alive} of {count} Ray nodes alive at {address}")


@main.command("submit", context_settings={"ignore_unknown_options": True})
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
        raise _user_error(f"submission to {address} failed: {err}") from None
    stdout.print(f"submitted {job_id}")
    if wait:
        status = jobs.wait(address, job_id, timeout)
        stdout.print(jobs.logs(address, job_id), end="", highlight=False, markup=False)
        stdout.print(f"{job_id}: {status}")
        if status != "SUCCEEDED":
            raise click.exceptions.Exit(1)


@main.group("jobs")
def jobs_group() -> None:
    """List, read and stop Ray jobs."""


@contextlib.contextmanager
def _jobs_api(address: str) -> Any:
    """An unreachable Jobs API, an unknown job id or a malformed address: one line, exit 2."""
    try:
        yield
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise _user_error(f"Ray Jobs API at {address}: {err}") from None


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


@main.group()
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
        raise _user_error(str(err)) from None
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
            raise _user_error(str(err)) from None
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
        raise _user_error(str(err)) from None
    table = Table(title=f"Demos: {file}", show_header=False)
    for key, value in summary.items():
        if key == "seeds":
            value = ", ".join(map(str, value)) if len(value) <= 20 else f"{len(value)} seeds"
        table.add_row(key, str(value))
    stdout.print(table)


@main.group()
def config() -> None:
    """Inspect and validate experiment configs."""


@config.command("show")
@click.option("--config", "config_path", type=click.Path(path_type=Path), help=CONFIG_HELP)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help=SET_HELP)
def config_show(config_path: Path | None, overrides: tuple[str, ...]) -> None:
    """Print the fully resolved config (bases merged, overrides applied) as YAML."""
    exp = _load(config_path, overrides, [])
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


@main.command()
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
