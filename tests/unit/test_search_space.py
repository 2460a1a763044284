"""Search spaces: validation before Ray starts, Tune domains, sampled points -> experiments."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from ray.tune.search.sample import Categorical, Float, Integer

from bidirpen_ray.config import ConfigError, load_config
from bidirpen_ray.tune.search_space import check_search_space, experiment_for, to_tune_space


def _exp(tmp_path: Path, space: str) -> tuple[object, Path]:
    path = tmp_path / "space.yaml"
    path.write_text(f"tune:\n  search_space:\n{space}")
    return load_config(path), path


def test_domains_follow_the_declared_distributions(tmp_path: Path) -> None:
    exp, _ = _exp(
        tmp_path,
        "    penalty.rho: {type: loguniform, low: 0.001, high: 0.1}\n"
        "    penalty.omega_f: {type: uniform, low: 0.2, high: 0.8}\n"
        "    penalty.norm: {type: choice, values: [l2, squared]}\n"
        "    algorithm.num_epochs: {type: randint, low: 2, high: 9}\n",
    )
    space = to_tune_space(exp)  # type: ignore[arg-type]
    assert isinstance(space["penalty.rho"], Float)
    assert space["penalty.rho"].lower == 0.001
    assert isinstance(space["penalty.norm"], Categorical)
    assert isinstance(space["algorithm.num_epochs"], Integer)
    check_search_space(exp, "space.yaml")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("space", "fragments"),
    [
        (
            "    penalty.rho: {type: uniform, low: -0.1, high: 0.1}\n",
            ["tune.search_space.penalty.rho", "-0.1", "greater than or equal to 0"],
        ),
        (
            "    curriculum.alpha: {type: uniform, low: 0.5, high: 1.5}\n",
            ["tune.search_space.curriculum.alpha", "1.5", "less than or equal to 1"],
        ),
        (
            "    penalty.omgea: {type: uniform, low: 0, high: 1}\n",
            ["penalty.omgea", "not a field"],
        ),
        (
            "    penalty.norm: {type: choice, values: [l2, cubic]}\n",
            ["penalty.norm", "'cubic'"],
        ),
    ],
)
def test_bad_bounds_and_fields_name_the_file_and_field(
    tmp_path: Path, space: str, fragments: list[str]
) -> None:
    exp, path = _exp(tmp_path, space)
    with pytest.raises(ConfigError) as err:
        check_search_space(exp, str(path))  # type: ignore[arg-type]
    message = str(err.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message


@pytest.mark.parametrize(
    ("space", "fragment"),
    [
        ("    penalty.rho: {type: gauss, low: 0, high: 1}\n", "'gauss'"),
        ("    penalty.rho: {type: uniform, low: 0.5, high: 0.1}\n", "must not exceed"),
    ],
)
def test_unknown_distribution_and_inverted_bounds_fail_at_load(
    tmp_path: Path, space: str, fragment: str
) -> None:
    with pytest.raises(ConfigError, match=fragment):
        _exp(tmp_path, space)


def test_cli_rejects_a_bad_search_space_before_ray_starts(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "tune:\n  search_space:\n    penalty.omega_dev: {type: uniform, low: -1, high: 1}\n"
    )
    tick = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "bidirpen_ray.cli", "tune", "--config", str(bad), "--no-tracking"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 2
    assert "tune.search_space.penalty.omega_dev" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "ray_results").exists()
    assert time.monotonic() - tick < 60


def test_sampled_point_and_variant_become_an_experiment() -> None:
    base = load_config(None, []).model_dump(mode="json")
    exp = experiment_for(base, {"penalty.rho": 0.02, "variant": "penalty_bidirectional", "seed": 3})
    assert exp.penalty.rho == 0.02
    assert exp.penalty.enabled
    assert exp.curriculum.bidirectional
    assert exp.seed == 3
    assert exp.variant == "penalty_bidirectional"
    with pytest.raises(ValueError, match="variant must be one of"):
        experiment_for(base, {"variant": "both"})


def _summary(score: float, cost: float, name: str) -> object:
    from bidirpen_ray.tune.runner import TrialSummary

    return TrialSummary(name, {"id": name}, "done", score, True, {"score": score, "cost": cost})


def test_pareto_front_keeps_the_non_dominated_trials() -> None:
    from bidirpen_ray.tune.runner import pareto_front

    trials = [
        _summary(0.9, 5.0, "a"),  # best score
        _summary(0.8, 1.0, "b"),  # best cost
        _summary(0.7, 3.0, "c"),  # dominated by b
        _summary(0.85, 2.0, "d"),  # trade-off
    ]
    front = pareto_front(trials, [("score", "max"), ("cost", "min")])  # type: ignore[arg-type]
    assert sorted(t.trial_id for t in front) == ["a", "b", "d"]
    single = pareto_front(trials, [("score", "max")])  # type: ignore[arg-type]
    assert [t.trial_id for t in single] == ["a"]


def test_multi_objective_search_uses_optuna_with_both_objectives(tmp_path: Path) -> None:
    from bidirpen_ray.tune.runner import _tune_config

    path = tmp_path / "mo.yaml"
    path.write_text(
        "tune:\n  objectives:\n    - {metric: score, mode: max}\n"
        "    - {metric: penalty_cost, mode: min}\n"
        "  search_space:\n    penalty.rho: {type: uniform, low: 0.0, high: 0.1}\n"
    )
    config = _tune_config(load_config(path), "tune")
    assert config.metric is None  # Tune's own metric/mode stay unset for multi-objective
    assert config.search_alg._metric == ["score", "penalty_cost"]  # type: ignore[union-attr]
    assert config.search_alg._mode == ["max", "min"]  # type: ignore[union-attr]
    path.write_text("tune:\n  objectives:\n    - {metric: score, mode: max}\n")
    with pytest.raises(ConfigError, match="at least two"):
        load_config(path)


@pytest.mark.parametrize(
    ("override", "fragment"),
    [
        ("ablation.algorithms=[ppo, dqn]", "algorithms must be a non-empty list"),
        ("ablation.variants=[]", "variants must be a non-empty list"),
        ("ablation.seeds=[1, 1]", "distinct"),
    ],
)
def test_bad_ablation_grids_are_rejected(override: str, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment):
        load_config(None, [override])
