"""ManiSkill experiments through the config bridge: env kwargs, demo cache path, curriculum (#4)."""

from __future__ import annotations

from pathlib import Path

import pytest

from bidirpen_ray.config import ConfigError, load_config
from bidirpen_ray.config.bridge import env_config_for
from bidirpen_ray.demos.cache import demo_path_for

REPO = Path(__file__).resolve().parents[2]


def test_pickcube_config_routes_maniskill_settings() -> None:
    exp = load_config(REPO / "tune_configs" / "pickcube.yaml")
    cfg = env_config_for(exp)
    assert cfg["name"] == "PickCube-v1"
    assert cfg["env_kwargs"] == {
        "control_mode": "pd_joint_delta_pos",
        "reward_mode": "sparse",
        "sim_backend": "cpu",
        "deviation_features": None,
    }
    curriculum = cfg["curriculum"]
    assert curriculum["bidirectional"] is True
    assert curriculum["forward_fraction"] == 0.5
    assert curriculum["reverse"]["success_streak"] == 3
    assert curriculum["forward"]["temperature"] == 0.1
    assert curriculum["demos"].endswith(
        ".bidirpen/demos/PickCube-v1/motionplanning/trajectory.state.pd_joint_delta_pos.physx_cpu.h5"
    )
    # Evaluation: ordinary starts, no curriculum, no penalty.
    evaluation = env_config_for(exp, evaluation=True)
    assert evaluation["curriculum"] is None
    assert evaluation["penalty"] is None


def test_baseline_on_maniskill_needs_no_demos() -> None:
    exp = load_config(None, ["env.name=PickCube-v1"])
    assert env_config_for(exp)["curriculum"] is None


def test_demo_path_follows_control_mode_and_explicit_file(tmp_path: Path) -> None:
    exp = load_config(None, ["env.name=PushCube-v1", "env.control_mode=pd_joint_pos"])
    assert demo_path_for(exp) == Path(".bidirpen/demos/PushCube-v1/motionplanning/trajectory.h5")
    own = tmp_path / "mine.h5"
    exp = load_config(None, ["env.name=PushCube-v1", f"env.demos={own}"])
    assert demo_path_for(exp) == own


def test_grid_maze_keeps_its_own_kwargs() -> None:
    exp = load_config(None, ["curriculum.bidirectional=true"])
    cfg = env_config_for(exp)
    assert cfg["curriculum"] is None
    assert cfg["env_kwargs"]["reverse_probability"] == 0.5
    assert "control_mode" not in cfg["env_kwargs"]


@pytest.mark.parametrize(
    ("override", "fragment"),
    [
        ("curriculum.reverse.start_weights=[0.5, 0.2]", "sum to 1"),
        ("curriculum.reverse.success_streak=0", "greater than 0"),
        ("curriculum.forward.staleness_coef=1.5", "less than or equal to 1"),
        ("env.reward_mode=shaped", "'sparse'"),
    ],
)
def test_bad_curriculum_and_env_values(override: str, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment):
        load_config(None, ["env.name=PickCube-v1", override])
