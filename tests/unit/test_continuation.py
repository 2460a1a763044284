"""``bidirpen ablate --continue-from``: which checkpoint each trial of a new job starts from, and
the refusals before Ray starts (``tune/continuation.py``).

The source folders are written here the way Tune and ``run_trial`` leave them: one
``run_trial_*/params.json`` per trial with its job's experiment and grid point, and
``checkpoint_<n>/bidirpen_trial.json`` folders.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from bidirpen_ray.config import load_config
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.tune.continuation import (
    CONTINUE_FROM_KEY,
    SOURCES_FILE,
    ContinuationError,
    continuation_sources,
    grid_point_key,
    read_sources,
    source_checkpoint,
    write_sources,
)


def _exp(*extra: str) -> ExperimentConfig:
    return load_config(
        None, ["name=cont", "stop.env_steps=2000", "ablation.variants=[baseline]", *extra]
    )


def _point(seed: int, variant: str = "baseline", algorithm: str = "ppo") -> dict[str, Any]:
    return {"algorithm.name": algorithm, "variant": variant, "seed": seed}


def _source_job(
    folder: Path, exp: ExperimentConfig, points: list[dict[str, Any]], checkpoints: int = 2
) -> Path:
    """An ablation folder as Tune leaves it: trials with params.json and checkpoints."""
    for index, params in enumerate(points):
        trial = folder / f"run_trial_abcde_{index:05d}"
        trial.mkdir(parents=True)
        config = {"experiment": exp.model_dump(mode="json"), "params": params}
        (trial / "params.json").write_text(json.dumps(config))
        for n in range(checkpoints):
            checkpoint = trial / f"checkpoint_{n:06d}"
            checkpoint.mkdir()
            (checkpoint / "bidirpen_trial.json").write_text(json.dumps({"iteration": 5 * n + 5}))
    return folder


def test_each_trial_of_the_grid_gets_the_newest_checkpoint_of_its_match(tmp_path: Path) -> None:
    old = _source_job(tmp_path / "ablation-a", _exp(), [_point(0), _point(1)])
    other = _source_job(tmp_path / "ablation-b", _exp(), [_point(2)], checkpoints=3)
    new = _exp(
        "name=longer", "stop.env_steps=5000", "ablation.seeds=[0,1,2]", "evaluation.episodes=7"
    )

    sources = continuation_sources(new, [old, other])

    assert sources == {
        grid_point_key(_point(0)): str(old / "run_trial_abcde_00000" / "checkpoint_000001"),
        grid_point_key(_point(1)): str(old / "run_trial_abcde_00001" / "checkpoint_000001"),
        grid_point_key(_point(2)): str(other / "run_trial_abcde_00000" / "checkpoint_000002"),
    }
    # A trial finds its own checkpoint from its Tune config (params in any key order).
    config = {
        CONTINUE_FROM_KEY: sources,
        "params": {"seed": 2, "variant": "baseline", "algorithm.name": "ppo"},
    }
    assert source_checkpoint(config) == other / "run_trial_abcde_00000" / "checkpoint_000002"
    assert source_checkpoint({"params": _point(2)}) is None


def test_a_grid_point_without_a_source_trial_is_refused_naming_what_there_is(
    tmp_path: Path,
) -> None:
    old = _source_job(tmp_path / "ablation-a", _exp(), [_point(0)])
    new = _exp("stop.env_steps=5000", "ablation.seeds=[0,1]")
    with pytest.raises(
        ContinuationError, match=r"no trial with a checkpoint for .*'seed': 1"
    ) as err:
        continuation_sources(new, [old])
    assert "'seed': 0" in str(err.value)  # what the folder does have


def test_a_trial_without_checkpoints_cannot_be_continued(tmp_path: Path) -> None:
    old = _source_job(tmp_path / "ablation-a", _exp(), [_point(0)], checkpoints=0)
    with pytest.raises(ContinuationError, match="none with a checkpoint"):
        continuation_sources(_exp("stop.env_steps=5000", "ablation.seeds=[0]"), [old])


def test_another_experiment_outside_the_budget_sections_is_refused(tmp_path: Path) -> None:
    old = _source_job(tmp_path / "ablation-a", _exp(), [_point(0)])
    new = _exp(
        "stop.env_steps=5000", "ablation.seeds=[0]", "penalty.rho=0.5", "env.max_episode_steps=9"
    )
    with pytest.raises(ContinuationError) as err:
        continuation_sources(new, [old])
    message = str(err.value)
    assert "penalty.rho (was 0.01, now 0.5)" in message
    assert "env.max_episode_steps" in message
    assert "may differ" in message


def test_the_variant_of_the_grid_point_is_compared_not_the_base_config(tmp_path: Path) -> None:
    # The base experiment's own penalty switch is overwritten by each grid point's variant.
    old = _source_job(tmp_path / "ablation-a", _exp(), [_point(0, "penalty")])
    new = _exp(
        "stop.env_steps=5000",
        "ablation.seeds=[0]",
        "ablation.variants=[penalty]",
        "penalty.enabled=false",
    )
    assert len(continuation_sources(new, [old])) == 1


def test_a_budget_that_does_not_go_beyond_the_source_is_refused(tmp_path: Path) -> None:
    old = _source_job(tmp_path / "ablation-a", _exp(), [_point(0)])
    with pytest.raises(
        ContinuationError, match=r"stop\.env_steps 2000 does not go beyond the 2000"
    ):
        continuation_sources(_exp("ablation.seeds=[0]"), [old])
    with pytest.raises(
        ContinuationError, match=r"stop\.iterations 10 does not go beyond iteration 10"
    ):
        continuation_sources(
            _exp("ablation.seeds=[0]", "stop.env_steps=5000", "stop.iterations=10"), [old]
        )


def test_the_same_trial_in_two_folders_is_refused(tmp_path: Path) -> None:
    a = _source_job(tmp_path / "ablation-a", _exp(), [_point(0)])
    b = _source_job(tmp_path / "ablation-b", _exp(), [_point(0)])
    with pytest.raises(ContinuationError, match="in both"):
        continuation_sources(_exp("stop.env_steps=5000", "ablation.seeds=[0]"), [a, b])


def test_a_folder_that_is_not_an_ablation_is_refused(tmp_path: Path) -> None:
    exp = _exp("stop.env_steps=5000")
    with pytest.raises(ContinuationError, match="no such folder"):
        continuation_sources(exp, [tmp_path / "missing"])
    (tmp_path / "storage" / "ablation-a").mkdir(parents=True)
    with pytest.raises(ContinuationError, match="not a `bidirpen ablate` experiment folder"):
        continuation_sources(exp, [tmp_path / "storage"])
    broken = tmp_path / "broken" / "run_trial_x"
    broken.mkdir(parents=True)
    (broken / "params.json").write_text("{not json")
    with pytest.raises(ContinuationError, match=r"params.json cannot be read"):
        continuation_sources(exp, [tmp_path / "broken"])


def test_the_job_keeps_its_sources_for_a_resume(tmp_path: Path) -> None:
    assert read_sources(tmp_path) == {}
    write_sources(tmp_path / "job", {"k": "/x/checkpoint_000001"})
    assert read_sources(tmp_path / "job") == {"k": "/x/checkpoint_000001"}
    (tmp_path / "job" / SOURCES_FILE).write_text("[1, 2")
    with pytest.raises(ContinuationError, match="cannot be read"):
        read_sources(tmp_path / "job")
