"""Continue an ablation's trials in a new, longer job: ``bidirpen ablate --continue-from DIR``.

``--resume`` carries an *interrupted* job on, but Tune never runs a finished (``TERMINATED``)
trial again, so a job that ran to its ``stop.env_steps`` cannot be given a larger budget. This
module lets a new job start each of its trials from the newest checkpoint of the matching trial
(same ``algorithm.name``, ``variant`` and ``seed``) of one or more earlier ablation jobs: the
algorithm with its replay buffer, the iteration count, the training seconds and the periodic
evaluation schedule (:meth:`~bidirpen_ray.training.TrainingRun.save`) carry on, so env steps and
minutes to a success target still count from the start of the first job.

Everything is checked before Ray starts (:func:`continuation_sources`):

* each folder is a Tune experiment folder of ``bidirpen ablate`` (``run_trial_*/params.json``);
* every trial of the new grid has exactly one source trial, with a checkpoint;
* the source trial's experiment equals the new one except in the sections that say how long and
  where a run goes (:data:`MAY_DIFFER`): continuing a run under another task, algorithm or penalty
  setting would be neither of the two runs;
* the new budget goes beyond the source's (``stop.env_steps``, ``stop.iterations``).

The new job records where it started from (:data:`SOURCES_FILE` in its experiment folder, read
again on ``--resume``) and tags each MLflow child run ``continued_from`` with the checkpoint.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.tracking.mlflow_run import flatten
from bidirpen_ray.tune.search_space import VARIANT_KEY, experiment_for

logger = logging.getLogger(__name__)

#: Trial config key: ``{grid point key: source checkpoint folder}`` (:func:`grid_point_key`).
CONTINUE_FROM_KEY = "continue_from"
#: The file in the new job's experiment folder listing the trials it continues.
SOURCES_FILE = "bidirpen_continued_from.json"
#: Dotted prefixes of fields that may differ between a trial and the trial it continues: how long
#: it runs, how and how often it is evaluated, where it is stored and recorded, the job's grid,
#: and where demos are cached (where, not what: the demo file itself is validated by the trial).
MAY_DIFFER = ("name", "stop.", "evaluation.", "tune.", "ablation.", "tracking.", "env.demo_dir")
_PARAMS = "params"
_EXPERIMENT = "experiment"


class ContinuationError(ValueError):
    """``--continue-from`` names something a new job cannot continue (the message says why)."""


def grid_point_key(params: Mapping[str, Any]) -> str:
    """A trial's grid point (``{"algorithm.name", "variant", "seed"}``) as a mapping key.

    The MLflow recorder (``tracking/tune_runs.py``) forms the same key to tag the child run; it
    is written out there rather than imported, since tracking sits below tune in the layers.
    """
    return json.dumps(dict(params), sort_keys=True)


def _newest_checkpoint(trial_dir: Path) -> Path | None:
    found = sorted(p for p in trial_dir.glob("checkpoint_*") if p.is_dir())
    return found[-1] if found else None


def _source_trials(folder: Path) -> dict[str, tuple[Path, dict[str, Any], dict[str, Any]]]:
    """``{grid point key: (newest checkpoint, params, experiment)}`` of one ablation folder."""
    if not folder.is_dir():
        raise ContinuationError(f"--continue-from {folder}: no such folder")
    trials: dict[str, tuple[Path, dict[str, Any], dict[str, Any]]] = {}
    param_files = sorted(folder.glob("run_trial_*/params.json"))
    if not param_files:
        raise ContinuationError(
            f"--continue-from {folder}: not a `bidirpen ablate` experiment folder (no "
            "run_trial_*/params.json in it); name the folder `ablation-<name>` under the job's "
            "tune.storage_path"
        )
    for params_file in param_files:
        try:
            config = json.loads(params_file.read_text())
            params = dict(config[_PARAMS])
            experiment = dict(config[_EXPERIMENT])
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ContinuationError(
                f"--continue-from {folder}: {params_file} cannot be read ({type(err).__name__}: "
                f"{err})"
            ) from None
        checkpoint = _newest_checkpoint(params_file.parent)
        if checkpoint is None:
            logger.warning("%s has no checkpoint; it cannot be continued", params_file.parent)
            continue
        trials[grid_point_key(params)] = (checkpoint, params, experiment)
    return trials


def _differences(old: ExperimentConfig, new: ExperimentConfig) -> list[str]:
    before = flatten(old.model_dump(mode="json"))
    after = flatten(new.model_dump(mode="json"))
    return [
        f"{key} (was {before.get(key)!r}, now {after.get(key)!r})"
        for key in sorted(set(before) | set(after))
        if not key.startswith(MAY_DIFFER) and before.get(key) != after.get(key)
    ]


def _check_budget(source: Path, old: ExperimentConfig, new: ExperimentConfig) -> None:
    if new.stop.env_steps <= old.stop.env_steps:
        raise ContinuationError(
            f"--continue-from: stop.env_steps {new.stop.env_steps} does not go beyond the "
            f"{old.stop.env_steps} that {source} ran to; set a larger stop.env_steps"
        )
    if new.stop.iterations is not None:
        state = json.loads((source / "bidirpen_trial.json").read_text())
        if new.stop.iterations <= int(state["iteration"]):
            raise ContinuationError(
                f"--continue-from: stop.iterations {new.stop.iterations} does not go beyond "
                f"iteration {state['iteration']} of {source}"
            )


def grid_points(exp: ExperimentConfig) -> list[dict[str, Any]]:
    """The ablation grid of ``exp``, one params dict per trial (as ``tune/runner.py`` builds it)."""
    ab = exp.ablation
    return [
        {"algorithm.name": algorithm, VARIANT_KEY: variant, "seed": seed}
        for algorithm in ab.algorithms
        for variant in ab.variants
        for seed in ab.seeds
    ]


def continuation_sources(exp: ExperimentConfig, folders: Sequence[Path]) -> dict[str, str]:
    """``{grid point key: checkpoint folder}`` for every trial of ``exp``'s ablation grid.

    ``exp`` must already have its demo paths made absolute (as ``run_job`` does), so that it
    compares with the source trials' experiments.

    Raises:
        ContinuationError: A folder is not an ablation folder; a trial of the grid has no source
            trial with a checkpoint, or two; a source's experiment differs outside
            :data:`MAY_DIFFER`; the new budget does not go beyond the source's.
    """
    found: dict[str, tuple[Path, dict[str, Any], dict[str, Any]]] = {}
    for folder in folders:
        for key, trial in _source_trials(Path(folder).resolve()).items():
            if key in found:
                raise ContinuationError(
                    f"--continue-from: {trial[1]} is in both {found[key][0].parent.parent} and "
                    f"{trial[0].parent.parent}; name one folder per trial"
                )
            found[key] = trial
    base = exp.model_dump(mode="json")
    sources: dict[str, str] = {}
    for params in grid_points(exp):
        key = grid_point_key(params)
        if key not in found:
            have = ", ".join(str(t[1]) for t in found.values()) or "none with a checkpoint"
            raise ContinuationError(
                f"--continue-from: no trial with a checkpoint for {params} in "
                f"{', '.join(str(f) for f in folders)} (they have: {have}); set ablation.seeds, "
                "ablation.variants and ablation.algorithms to trials they hold"
            )
        checkpoint, old_params, old_experiment = found[key]
        old = experiment_for(old_experiment, old_params)
        new = experiment_for(base, params)
        differences = _differences(old, new)
        if differences:
            raise ContinuationError(
                f"--continue-from: {checkpoint.parent} ran another experiment than this job's "
                f"{params}: "
                + "; ".join(differences[:6])
                + ("; …" if len(differences) > 6 else "")
                + ". Only the sections "
                + ", ".join(p.rstrip(".") for p in MAY_DIFFER)
                + " may differ; set the others as the source job had them"
            )
        _check_budget(checkpoint, old, new)
        sources[key] = str(checkpoint)
    return sources


def write_sources(path: Path, sources: Mapping[str, str]) -> None:
    """Write :data:`SOURCES_FILE` into the new job's experiment folder ``path``."""
    path.mkdir(parents=True, exist_ok=True)
    (path / SOURCES_FILE).write_text(json.dumps(dict(sources), indent=1, sort_keys=True) + "\n")


def read_sources(path: Path) -> dict[str, str]:
    """The sources a job started with (``{}`` for a job that continues none)."""
    file = path / SOURCES_FILE
    if not file.exists():
        return {}
    try:
        return {str(k): str(v) for k, v in json.loads(file.read_text()).items()}
    except (OSError, ValueError, AttributeError) as err:
        raise ContinuationError(
            f"{file} cannot be read ({type(err).__name__}: {err}); it lists the checkpoints this "
            "job's trials continue from"
        ) from None


def source_checkpoint(config: Mapping[str, Any]) -> Path | None:
    """The checkpoint a trial (its Tune config) continues from, if its job continues one."""
    sources = config.get(CONTINUE_FROM_KEY) or {}
    found = sources.get(grid_point_key(config.get(_PARAMS) or {}))
    return None if found is None else Path(found)
