"""Record one training run in MLflow: resolved config as params, learning curve as step metrics.

Default store: ``sqlite:///mlflow.db`` in the working folder (MLflow ≥ 3.7's own default; the plain
file store errors from 3.13 on). A server URI (``http://127.0.0.1:5000``) works the same way.
"""

from __future__ import annotations

import math
import subprocess
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import mlflow
import ray

from bidirpen_ray.config.loader import config_to_yaml
from bidirpen_ray.config.schema import ExperimentConfig

#: MLflow's limit on one param value's length.
MAX_PARAM_LENGTH = 6000


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> ``{"dotted.key": value}`` (the form MLflow params take)."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            flat.update(flatten(value, dotted + "."))
        else:
            flat[dotted] = value
    return flat


def git_commit(path: Path | None = None) -> str:
    """The commit of the source tree, or ``unknown`` outside a git checkout."""
    where = path or Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, check=True
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return out.stdout.strip()


class RunRecorder:
    """Thin handle on an active MLflow run; finite metrics only (NaN marks "no episode yet")."""

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id

    def log_metrics(self, values: Mapping[str, float], step: int) -> None:
        finite = {k: float(v) for k, v in values.items() if math.isfinite(float(v))}
        if finite:
            mlflow.log_metrics(finite, step=step, run_id=self.run_id)


@contextmanager
def recorded_run(exp: ExperimentConfig, run_name: str | None = None) -> Iterator[RunRecorder]:
    """Open an MLflow run for ``exp`` with its resolved config, tags and config artifact."""
    mlflow.set_tracking_uri(exp.tracking.tracking_uri)
    mlflow.set_experiment(exp.tracking.experiment_name)
    tags = {
        "git_commit": git_commit(),
        "algorithm": exp.algorithm.name,
        "variant": exp.variant,
        "env": exp.env.name,
        "seed": str(exp.seed),
        "ray_version": ray.__version__,
    }
    with mlflow.start_run(run_name=run_name or exp.name, tags=tags) as run:
        params = {
            key: str(value)[:MAX_PARAM_LENGTH]
            for key, value in flatten(exp.model_dump(mode="json")).items()
        }
        mlflow.log_params(params)
        mlflow.log_text(config_to_yaml(exp), "config.yaml")
        yield RunRecorder(run.info.run_id)
