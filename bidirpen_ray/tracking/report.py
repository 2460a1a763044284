"""Reports from MLflow alone: the paper's Table I, per-algorithm heatmaps (Fig. 8–12), learning
curves with interval bands, and a markdown summary (§V; docs/method.md "Evaluation protocol",
paragraph "Seeds and intervals").

The data is an ablation's parent run and its child runs (one per algorithm × variant × seed), as
:mod:`bidirpen_ray.tracking.tune_runs` recorded them; nothing is read from Ray's result folders,
so the report regenerates in a new process, on another machine, from the tracking store only.

Intervals: Table I and the heatmaps give the mean success rate over seeds with a 95 % percentile
bootstrap interval (10 000 resamples, seeded, so the same runs give the same table); learning
curves give the mean over seeds with a 95 % normal-approximation band (mean ± 1.96 · s / √n).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mlflow.tracking import MlflowClient
from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID

from bidirpen_ray import metrics
from bidirpen_ray.config.schema import VARIANTS
from bidirpen_ray.tracking.tune_runs import TAG_JOB, TAG_NAME

#: Column titles of Table I, in the paper's order.
VARIANT_TITLES = {
    "baseline": "Baseline",
    "penalty": "w/ Penalty",
    "bidirectional": "w/ Bidirectional",
    "penalty_bidirectional": "w/ Penalty + Bidirectional",
}
CURVE_METRIC = metrics.result_key(metrics.SUCCESS_RATE)


class ReportError(ValueError):
    """The tracking store holds no (complete) job of that name."""


@dataclass(frozen=True)
class TrialRecord:
    run_id: str
    algorithm: str
    variant: str
    seed: int
    success_rate: float | None


@dataclass(frozen=True)
class Cell:
    """One Table I cell: success over seeds."""

    mean: float
    low: float
    high: float
    n: int


def bootstrap_interval(
    values: Sequence[float], *, level: float = 0.95, resamples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean (a single value gives a zero-width interval)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("bootstrap_interval needs at least one value")
    if x.size == 1:
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1.0 - alpha))


def find_job(client: MlflowClient, experiment_name: str, name: str, job: str = "ablation") -> Any:
    """The newest parent run of job ``job`` named ``name``."""
    experiment = client.get_experiment_by_name(experiment_name)
    if experiment is None:
        raise ReportError(f"no MLflow experiment {experiment_name!r} in this tracking store")
    runs = client.search_runs(
        [experiment.experiment_id],
        filter_string=f"tags.`{TAG_JOB}` = '{job}' and tags.`{TAG_NAME}` = '{name}'",
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    if not runs:
        raise ReportError(
            f"no {job} named {name!r} in MLflow experiment {experiment_name!r} "
            f"(run `bidirpen ablate` with name: {name})"
        )
    return runs[0]


def trial_records(client: MlflowClient, parent: Any) -> list[TrialRecord]:
    """The child runs of ``parent`` as records (success = protocol evaluation, None if absent)."""
    children = client.search_runs(
        [parent.info.experiment_id],
        filter_string=f"tags.`{MLFLOW_PARENT_RUN_ID}` = '{parent.info.run_id}'",
        max_results=10_000,
    )
    records = []
    for run in children:
        tags = run.data.tags
        records.append(
            TrialRecord(
                run_id=run.info.run_id,
                algorithm=tags.get("algorithm", "?"),
                variant=tags.get("variant", "?"),
                seed=int(tags.get("seed", -1)),
                success_rate=run.data.metrics.get(metrics.EVAL_SUCCESS_RATE),
            )
        )
    return records


def table_i(records: Sequence[TrialRecord]) -> dict[str, dict[str, Cell]]:
    """``{algorithm: {variant: Cell}}`` over the evaluated records."""
    table: dict[str, dict[str, Cell]] = {}
    for algorithm in sorted({r.algorithm for r in records}):
        row: dict[str, Cell] = {}
        for variant in VARIANTS:
            values = [
                r.success_rate
                for r in records
                if r.algorithm == algorithm and r.variant == variant and r.success_rate is not None
            ]
            if values:
                low, high = bootstrap_interval(values)
                row[variant] = Cell(float(np.mean(values)), low, high, len(values))
        table[algorithm] = row
    return table


def table_rows(table: dict[str, dict[str, Cell]], decimals: int = 1) -> list[list[str]]:
    """Table I as text rows: the algorithm, then per configuration ``mean% [low, high] (n=k)``."""
    rows = []
    for algorithm, row in table.items():
        cells = [algorithm.upper()]
        for variant in VARIANT_TITLES:
            c = row.get(variant)
            cells.append(
                "–"
                if c is None
                else f"{100 * c.mean:.1f}% [{100 * c.low:.{decimals}f}, "
                f"{100 * c.high:.{decimals}f}] (n={c.n})"
            )
        rows.append(cells)
    return rows


def table_markdown(table: dict[str, dict[str, Cell]]) -> str:
    """Table I as markdown: mean success % [95 % CI] (n seeds)."""
    head = "| Algorithm | " + " | ".join(VARIANT_TITLES.values()) + " |"
    rule = "|---" * (len(VARIANT_TITLES) + 1) + "|"
    lines = [head, rule, *("| " + " | ".join(row) + " |" for row in table_rows(table))]
    return "\n".join(lines) + "\n"


def heatmap(algorithm: str, row: dict[str, Cell], path: Path) -> Path:
    """Fig. 8–12: a 2 × 2 heatmap (penalty off/on × bidirectional off/on) of success rates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.full((2, 2), np.nan)
    labels = [["", ""], ["", ""]]
    for variant, (penalty_on, bidirectional_on) in VARIANTS.items():
        cell = row.get(variant)
        if cell is not None:
            i, j = int(penalty_on), int(bidirectional_on)
            grid[i, j] = cell.mean
            labels[i][j] = f"{100 * cell.mean:.1f}%\n[{100 * cell.low:.0f}, {100 * cell.high:.0f}]"
    fig, ax = plt.subplots(figsize=(5.4, 3.8))
    image = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="viridis")
    for i in range(2):
        for j in range(2):
            # Dark text on the bright end of viridis, white on the dark end.
            color = "black" if np.isfinite(grid[i, j]) and grid[i, j] > 0.6 else "white"
            ax.text(j, i, labels[i][j], ha="center", va="center", color=color, fontsize=9)
    ax.set_xticks([0, 1], ["forward only", "bidirectional"])
    ax.set_yticks([0, 1], ["no penalty", "penalty"])
    ax.set_title(f"{algorithm.upper()}: success rate (mean, 95% CI)")
    fig.colorbar(image, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def learning_curves(
    client: MlflowClient, records: Sequence[TrialRecord], path: Path, points: int = 50
) -> Path:
    """Training success vs env steps per algorithm × variant: mean over seeds with a 95 % band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    algorithms = sorted({r.algorithm for r in records})
    fig, axes = plt.subplots(
        1, len(algorithms), figsize=(5.5 * len(algorithms), 3.8), squeeze=False
    )
    for ax, algorithm in zip(axes[0], algorithms, strict=True):
        for variant, title in VARIANT_TITLES.items():
            curves = []
            for r in records:
                if r.algorithm != algorithm or r.variant != variant:
                    continue
                history = client.get_metric_history(r.run_id, CURVE_METRIC)
                if history:
                    steps = np.array([m.step for m in history], dtype=np.float64)
                    values = np.array([m.value for m in history], dtype=np.float64)
                    order = np.argsort(steps)
                    curves.append((steps[order], values[order]))
            if not curves:
                continue
            end = min(s[-1] for s, _ in curves)
            start = max(s[0] for s, _ in curves)
            if end <= start:
                continue
            grid = np.linspace(start, end, points)
            ys = np.stack([np.interp(grid, s, v) for s, v in curves])
            mean = ys.mean(axis=0)
            half = 1.96 * ys.std(axis=0, ddof=1) / np.sqrt(len(ys)) if len(ys) > 1 else 0 * mean
            ax.plot(grid, mean, label=f"{title} (n={len(ys)})")
            ax.fill_between(grid, mean - half, mean + half, alpha=0.2)
        ax.set_title(algorithm.upper())
        ax.set_xlabel("env steps")
        ax.set_ylabel("training success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


@dataclass(frozen=True)
class Report:
    table: dict[str, dict[str, Cell]]
    markdown: str
    files: list[Path]
    parent_run_id: str
    missing: int


def build_report(
    tracking_uri: str, experiment_name: str, name: str, out_dir: Path, *, log_artifacts: bool = True
) -> Report:
    """Regenerate Table I, heatmaps, curves and the summary of ablation ``name`` from MLflow.

    Raises:
        ReportError: No such ablation, or none of its trials has an evaluation yet.
    """
    client = MlflowClient(tracking_uri=tracking_uri)
    parent = find_job(client, experiment_name, name)
    records = trial_records(client, parent)
    evaluated = [r for r in records if r.success_rate is not None]
    if not evaluated:
        raise ReportError(f"ablation {name!r} has {len(records)} trial runs but none evaluated yet")
    table = table_i(evaluated)
    out_dir.mkdir(parents=True, exist_ok=True)
    table_md = table_markdown(table)
    files = [out_dir / "table_i.md"]
    files[0].write_text(table_md)
    for algorithm, row in table.items():
        files.append(heatmap(algorithm, row, out_dir / f"heatmap_{algorithm}.png"))
    files.append(learning_curves(client, evaluated, out_dir / "learning_curves.png"))
    missing = len(records) - len(evaluated)
    summary = [
        f"# Ablation `{name}`",
        "",
        f"MLflow parent run `{parent.info.run_id}` (experiment `{experiment_name}`), "
        f"{len(evaluated)} evaluated trials"
        + (f", {missing} without an evaluation (not counted)" if missing else "")
        + ".",
        "Success = protocol evaluation (deterministic policy, ordinary initial distribution); "
        "cells are mean over seeds with a 95 % bootstrap interval.",
        "",
        table_md,
        *[f"![{p.stem}]({p.name})" for p in files if p.suffix == ".png"],
        "",
    ]
    summary_path = out_dir / "summary.md"
    summary_path.write_text("\n".join(summary))
    files.append(summary_path)
    if log_artifacts:
        for path in files:
            client.log_artifact(parent.info.run_id, str(path), artifact_path="report")
    return Report(table, table_md, files, parent.info.run_id, missing)
