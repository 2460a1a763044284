"""TD-MPC2's settings (§VI.D): what cannot plan is refused before training, with exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bidirpen_ray.config import ConfigError, load_config


def _write(tmp_path: Path, tdmpc2: str) -> Path:
    path = tmp_path / "tdmpc2.yaml"
    path.write_text(
        "env:\n  name: PushCube-v1\n  reward_mode: sparse\n"
        f"algorithm:\n  name: tdmpc2\n  tdmpc2:\n{tdmpc2}"
    )
    return path


@pytest.mark.parametrize(
    ("tdmpc2", "fragment"),
    [
        ("    horizon: 0\n", "horizon must be >= 1, got 0"),
        ("    num_samples: 0\n    num_elites: 0\n", "num_samples must be >= 1, got 0"),
        ("    num_samples: 8\n    num_elites: 9\n", "num_elites must lie in [1, num_samples = 8]"),
        ("    latent_dim: 60\n", "latent_dim (60) must be a multiple of simnorm_dim (8)"),
        ("    utd_ratio: 0\n", "utd_ratio must be > 0"),
        ("    activation: gelu\n", "activation"),
    ],
)
def test_cli_refuses_settings_that_cannot_plan_with_exit_2(
    tmp_path: Path, tdmpc2: str, fragment: str
) -> None:
    path = _write(tmp_path, tdmpc2)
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


def test_discrete_tasks_are_refused_with_what_would_work() -> None:
    with pytest.raises(ConfigError, match="use a ManiSkill task"):
        load_config(None, ["algorithm.name=tdmpc2", "env.name=GridMaze-5x5-v0"])


def test_demo_seeding_takes_either_reward() -> None:
    """The seeded demos are relabelled with the training env's reward, sparse or dense."""
    base = ["algorithm.name=tdmpc2", "env.name=PushCube-v1", "algorithm.tdmpc2.seed_demos=true"]
    for mode in ("dense", "sparse"):
        exp = load_config(None, [*base, f"env.reward_mode={mode}"])
        assert exp.algorithm.tdmpc2.seed_demos is True


def test_defaults_build_the_small_model_and_quarter_mppi() -> None:
    from bidirpen_ray.algorithms.tdmpc2.builder import tdmpc2_config

    exp = load_config(
        None, ["algorithm.name=tdmpc2", "env.name=PushCube-v1", "curriculum.bidirectional=true"]
    )
    config = tdmpc2_config(exp)
    assert config.tdmpc2_settings is exp.algorithm.tdmpc2  # handed whole
    assert config.tdmpc2_settings.latent_dim == 64
    assert config.tdmpc2_settings.activation == "silu"
    assert config.mppi_config.num_samples == 128
    assert config.mppi_config.iterations == 4
    assert config.mppi_config.horizon == 3
    assert config.mppi_config.discount == exp.algorithm.gamma
    assert config.bidirectional
    assert config.alpha == exp.curriculum.alpha
    assert config.lr == exp.algorithm.tdmpc2.lr
    assert config.train_batch_size_per_learner == exp.algorithm.tdmpc2.batch_size


def test_a_config_without_the_settings_is_refused_with_what_to_do() -> None:
    from bidirpen_ray.algorithms.tdmpc2.tdmpc2 import TDMPC2Config

    with pytest.raises(ValueError, match="tdmpc2_config"):
        TDMPC2Config().tdmpc2  # noqa: B018
