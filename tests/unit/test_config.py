"""Typed experiment configs: shipped YAML, ``base:`` inheritance, overrides, and user errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bidirpen_ray.config import ConfigError, ExperimentConfig, config_to_yaml, load_config

REPO = Path(__file__).resolve().parents[2]
SHIPPED = sorted((REPO / "tune_configs").rglob("*.yaml"))


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_yaml_loads(path: Path) -> None:
    config = load_config(path)
    assert isinstance(config, ExperimentConfig)


def test_shipped_configs_exist() -> None:
    assert len(SHIPPED) >= 3


def test_base_yaml_holds_the_paper_defaults() -> None:
    config = load_config(REPO / "tune_configs" / "base.yaml")
    assert config.algorithm.lr == pytest.approx(3e-4)
    assert config.algorithm.gamma == pytest.approx(0.99)
    assert config.penalty.omega_dev == pytest.approx(0.7)
    assert config.penalty.omega_unused == pytest.approx(0.3)
    assert config.variant == "baseline"


def test_base_inheritance_merges_sections_and_leaf_wins(tmp_path: Path) -> None:
    write(tmp_path, "root.yaml", "penalty:\n  rho: 0.5\n  omega_f: 0.2\nseed: 3\n")
    write(tmp_path, "mid.yaml", "base: root.yaml\npenalty:\n  omega_f: 0.9\n")
    leaf = write(tmp_path, "leaf.yaml", "base: [mid.yaml]\nseed: 7\n")
    config = load_config(leaf)
    assert config.penalty.rho == 0.5  # from root, untouched by mid
    assert config.penalty.omega_f == 0.9  # mid overrides root
    assert config.seed == 7  # leaf overrides root


def test_overrides_parse_yaml_values_and_win_over_files(tmp_path: Path) -> None:
    path = write(tmp_path, "a.yaml", "penalty:\n  rho: 0.5\n")
    config = load_config(
        path,
        ["penalty.rho=1e-3", "penalty.enabled=true", "algorithm.hidden_sizes=[32, 16]"],
    )
    assert config.penalty.rho == pytest.approx(1e-3)
    assert config.penalty.enabled is True
    assert config.algorithm.hidden_sizes == [32, 16]
    assert config.variant == "penalty"


def test_resolved_yaml_round_trips(tmp_path: Path) -> None:
    config = load_config(None, ["penalty.threshold=0.25", "curriculum.bidirectional=true"])
    path = write(tmp_path, "resolved.yaml", config_to_yaml(config))
    assert load_config(path) == config


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        (
            "penalty:\n  omgea_f: 1\n",
            ["penalty.omgea_f is not a known key", "allowed keys in 'penalty'", "omega_f"],
        ),
        ("penalty:\n  omega_f: -1\n", ["penalty.omega_f = -1", "greater than or equal to 0"]),
        ("penalty:\n  rho: -0.1\n", ["penalty.rho = -0.1"]),
        ("curriculum:\n  alpha: 1.5\n", ["curriculum.alpha = 1.5", "less than or equal to 1"]),
        ("curriculum:\n  forward_fraction: -0.2\n", ["curriculum.forward_fraction = -0.2"]),
        ("env:\n  name: nope\n", ["env.name = 'nope'", "allowed: ", "GridMaze-8x8-v0"]),
        ("algorithm:\n  name: dqn\n", ["algorithm.name = 'dqn'", "allowed: ppo"]),
        ("algorithm:\n  lr: fast\n", ["algorithm.lr = 'fast'", "valid number"]),
        ("penalty:\n  norm: l3\n", ["penalty.norm = 'l3'", "'squared' or 'l2'"]),
        ("bogus: 1\n", ["bogus is not a known key", "allowed keys in the top level"]),
        (
            "tune:\n  checkpoints_to_keep: 1\n",
            ["tune.checkpoints_to_keep = 1", "greater than or equal to 2"],
        ),
        (
            "algorithm:\n  name: tdmpc2\n  sampling_connectors: lean\n",
            ["sampling_connectors: lean serves stateless RLModules", "auto or rllib"],
        ),
        (
            "algorithm:\n  sampling_connectors: fast\n",
            ["algorithm.sampling_connectors = 'fast'", "'auto', 'lean' or 'rllib'"],
        ),
        (
            "algorithm:\n  train_batch_size: 32\n  minibatch_size: 64\n",
            ["minibatch_size (64) must not exceed train_batch_size (32)"],
        ),
        (
            "tune:\n  search_space:\n    penalty.rho: {type: gauss, low: 0, high: 1}\n",
            ["tune.search_space.penalty.rho.type = 'gauss'", "'uniform'"],
        ),
        (
            "tune:\n  search_space:\n    penalty.rho: {type: uniform, low: 2, high: 1}\n",
            ["low (2.0) must not exceed high (1.0)"],
        ),
        (
            "tune:\n  search_space:\n    penalty.rho: {type: uniform, low: 0, hi: 1}\n",
            ["hi is not a known key", "allowed keys in 'tune.search_space.penalty.rho'", "high"],
        ),
    ],
)
def test_bad_values_name_file_path_value_and_allowed(
    tmp_path: Path, text: str, fragments: list[str]
) -> None:
    path = write(tmp_path, "bad.yaml", text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message


def test_error_points_at_the_base_file_that_set_the_value(tmp_path: Path) -> None:
    base = write(tmp_path, "base.yaml", "penalty:\n  omega_r: -2\n")
    leaf = write(tmp_path, "leaf.yaml", "base: base.yaml\npenalty:\n  rho: 0.1\n")
    with pytest.raises(ConfigError, match=r"penalty\.omega_r") as info:
        load_config(leaf)
    assert f"config error in {base}:" in str(info.value)


def test_error_points_at_the_override(tmp_path: Path) -> None:
    path = write(tmp_path, "ok.yaml", "seed: 1\n")
    with pytest.raises(ConfigError, match=r"in --set curriculum.alpha=2: curriculum.alpha = 2"):
        load_config(path, ["curriculum.alpha=2"])


def test_all_problems_reported_at_once(tmp_path: Path) -> None:
    path = write(tmp_path, "bad.yaml", "penalty:\n  omega_f: -1\n  omega_r: -1\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert "penalty.omega_f" in str(info.value)
    assert "penalty.omega_r" in str(info.value)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("penalty: [1, 2\n", "invalid YAML"),
        ("- 1\n- 2\n", "top level must be a mapping"),
        ("base: 3\n", "field 'base' = 3 is not allowed"),
        ("base: missing.yaml\n", "does not exist"),
    ],
)
def test_file_level_errors(tmp_path: Path, text: str, fragment: str) -> None:
    path = write(tmp_path, "bad.yaml", text)
    with pytest.raises(ConfigError, match=fragment):
        load_config(path)


def test_yaml_syntax_error_names_line(tmp_path: Path) -> None:
    path = write(tmp_path, "bad.yaml", "seed: 1\npenalty:\n  rho: [0.1\n")
    with pytest.raises(ConfigError, match=r"line \d+, column \d+"):
        load_config(path)


def test_base_cycle_is_detected(tmp_path: Path) -> None:
    write(tmp_path, "a.yaml", "base: b.yaml\n")
    b = write(tmp_path, "b.yaml", "base: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(b)


@pytest.mark.parametrize("override", ["penalty.rho", "=3", "penalty..rho=1"])
def test_malformed_override(override: str) -> None:
    with pytest.raises(ConfigError, match=r"expected 'dotted\.key=value'"):
        load_config(None, [override])


def test_override_into_a_value_is_rejected() -> None:
    with pytest.raises(ConfigError, match="is a value, not a section"):
        load_config(None, ["seed=1", "seed.x=2"])


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("whatever: 1\n", "whatever is not a known key"),
        ("penalty:\n  omega_f: -1\n", "penalty.omega_f = -1"),
        ("env:\n  name: nope\n", "env.name = 'nope'"),
    ],
)
def test_cli_exits_2_with_one_message_and_no_traceback(
    tmp_path: Path, text: str, fragment: str
) -> None:
    path = write(tmp_path, "bad.yaml", text)
    proc = subprocess.run(
        [sys.executable, "-m", "bidirpen_ray.cli", "train", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert fragment in proc.stderr
    assert str(path) in proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout


def test_cli_rejects_unknown_variant() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "bidirpen_ray.cli", "train", "--variant", "both"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "penalty_bidirectional" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_validate_reports_each_file(tmp_path: Path) -> None:
    good = write(tmp_path, "good.yaml", "seed: 1\n")
    bad = write(tmp_path, "bad.yaml", "seed: -1\n")
    proc = subprocess.run(
        [sys.executable, "-m", "bidirpen_ray.cli", "config", "validate", str(good), str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert f"✓ {good}" in proc.stderr
    assert "seed = -1" in proc.stderr


@pytest.mark.parametrize(
    ("algorithm", "setting", "lean"),
    [
        ("ppo", "auto", True),
        ("rlpd", "auto", True),
        ("tdmpc2", "auto", False),
        ("dp", "auto", False),
        ("sac", "rllib", False),
        ("ppo_kl", "lean", True),
    ],
)
def test_sampling_connectors_auto_is_lean_for_stateless_modules_only(
    algorithm: str, setting: str, lean: bool
) -> None:
    from bidirpen_ray.runtime.sampling_path import uses_lean_sampling

    config = load_config(
        None,
        [
            "env.name=PushCube-v1",
            f"algorithm.name={algorithm}",
            f"algorithm.sampling_connectors={setting}",
        ],
    )
    assert uses_lean_sampling(config) is lean
