"""ManiSkill experiments through the config bridge: env kwargs, demo cache path, curriculum."""

from __future__ import annotations

from pathlib import Path

import pytest

from bidirpen_ray.config import ConfigError, load_config
from bidirpen_ray.config.demos import demo_path_for, needs_demos
from bidirpen_ray.config.specs import rlpd_demo_spec
from bidirpen_ray.runtime.bridge import env_config_for
from bidirpen_ray.specs import CurriculumSpec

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
        # Training episodes end on success unless the config says otherwise.
        "terminate_on_success": True,
    }
    curriculum = cfg["curriculum"]
    assert isinstance(curriculum, CurriculumSpec)
    assert curriculum.bidirectional is True
    assert curriculum.forward_fraction == 0.5
    assert curriculum.reverse.success_streak == 3
    assert curriculum.reverse.start_weights == (0.5, 0.25, 0.125, 0.0625, 0.0625)
    assert curriculum.forward.temperature == 0.1
    assert curriculum.demos.endswith(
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


def test_grid_maze_gets_reverse_starts_from_the_curriculum_wrapper() -> None:
    exp = load_config(None, ["curriculum.bidirectional=true", "curriculum.forward_fraction=0.75"])
    cfg = env_config_for(exp)
    # λ reaches the env only through the wrapper's spec, never as an env kwarg.
    assert cfg["curriculum"].forward_fraction == 0.75
    assert cfg["curriculum"].demos.endswith(
        ".bidirpen/demos/GridMaze-8x8-v0/bfs/trajectory.onehot.random4.h5"
    )
    assert cfg["env_kwargs"] == {
        "random_start": True,
        "min_start_distance": 4,
        "observation": "onehot",
    }
    assert env_config_for(exp, evaluation=True)["curriculum"] is None


def test_forward_only_grid_runs_need_no_demos_and_no_wrapper() -> None:
    for variant in (["penalty.enabled=true"], []):
        exp = load_config(None, variant)
        assert env_config_for(exp)["curriculum"] is None
        assert not needs_demos(exp)
    assert needs_demos(load_config(None, ["algorithm.name=ppo_kl"]))
    assert needs_demos(load_config(None, ["algorithm.name=rlpd"]))
    assert not needs_demos(
        load_config(None, ["algorithm.name=rlpd", "algorithm.rlpd.demo_fraction=0"])
    )


def test_rlpd_on_maniskill_reads_the_demo_file() -> None:
    exp = load_config(None, ["env.name=PickCube-v1", "algorithm.name=rlpd"])
    assert needs_demos(exp)
    spec = rlpd_demo_spec(exp)
    assert spec is not None
    assert spec.env_id == "PickCube-v1"
    assert spec.env_kwargs == {"control_mode": "pd_joint_delta_pos"}
    # No offline half, no demo file needed for it.
    off = load_config(
        None, ["env.name=PickCube-v1", "algorithm.name=rlpd", "algorithm.rlpd.demo_fraction=0"]
    )
    assert rlpd_demo_spec(off) is None


@pytest.mark.parametrize(
    ("override", "fragment"),
    [
        ("algorithm.rlpd.demo_fraction=1.5", "less than or equal to 1"),
        ("algorithm.rlpd.demo_fraction=-0.1", "greater than or equal to 0"),
        ("algorithm.rlpd.utd_ratio=0", "greater than 0"),
        ("algorithm.rlpd.utd_ratio=-1", "greater than 0"),
        ("algorithm.rlpd.actor_update_every=0", "greater than 0"),
        ("algorithm.sac.n_step=3", "one-step transitions"),
    ],
)
def test_bad_rlpd_values_are_refused(override: str, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment):
        load_config(None, ["env.name=PickCube-v1", "algorithm.name=rlpd", override])


def test_stock_sac_takes_no_penalty_and_no_curriculum() -> None:
    exp = load_config(
        None,
        ["env.name=PickCube-v1", "algorithm.name=rllib_sac", "penalty.enabled=false"],
    )
    assert exp.variant == "baseline"
    for switch in ("penalty.enabled=true", "curriculum.bidirectional=true"):
        with pytest.raises(ConfigError, match="stock reference row"):
            load_config(None, ["env.name=PickCube-v1", "algorithm.name=rllib_sac", switch])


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
