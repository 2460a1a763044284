"""Demos by motion planning in ManiSkill's trajectory format, on the real CPU simulator."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from bidirpen_ray.demos.maniskill_format import DemoFileError, load_demos
from bidirpen_ray.demos.motion_planning import (
    DemoGenerationError,
    generate_demos,
    supported_tasks,
)
from bidirpen_ray.envs.maniskill import ManiSkillEnv

#: PickCube-v1's state observation: index of ``is_grasped``, computed by ManiSkill from the
#: last simulation step's contacts, so it is stale right after a state is restored.
PICKCUBE_IS_GRASPED = 18
#: Tolerance of a restored observation against the recorded one (float32 round trip).
OBS_ATOL = 1e-5
#: Tolerance one simulated step after a restore (see the test).
STEP_ATOL = 0.02


def _original(demo_dir: Path) -> Path:
    return demo_dir / "PickCube-v1" / "motionplanning" / "trajectory.h5"


def test_generated_pair_is_maniskill_trajectory_format(pickcube_demo_dir: Path) -> None:
    h5_path = _original(pickcube_demo_dir)
    meta = json.loads(h5_path.with_suffix(".json").read_text())
    assert meta["env_info"]["env_id"] == "PickCube-v1"
    assert meta["source_type"] == "motionplanning"
    episodes = meta["episodes"]
    assert [e["reset_kwargs"]["seed"] for e in episodes] == [0, 1, 2, 3]
    with h5py.File(h5_path) as f:
        for e in episodes:
            group = f[f"traj_{e['episode_id']}"]
            T = e["elapsed_steps"]
            assert group["actions"].shape == (T, 8)
            assert group["obs"].shape == (T + 1, 42)
            assert group["success"].shape == (T,)
            assert group["env_states/actors/cube"].shape[0] == T + 1
            assert bool(group["success"][-1])
    demos = load_demos(h5_path, env_id="PickCube-v1", control_mode="pd_joint_pos")
    assert demos.seeds == (0, 1, 2, 3)
    assert all(t.succeeded for t in demos.trajectories)


def test_maniskill_replay_tool_converted_our_demos(pickcube_demos: Path) -> None:
    # The pd_joint_delta_pos file was written by ManiSkill's replay_trajectory from ours.
    demos = load_demos(pickcube_demos, env_id="PickCube-v1", control_mode="pd_joint_delta_pos")
    assert len(demos.trajectories) >= 3
    assert all(t.succeeded for t in demos.trajectories)


@pytest.mark.parametrize("control_mode", ["pd_joint_pos", "pd_joint_delta_pos"])
def test_replaying_demo_actions_from_its_seed_succeeds(
    pickcube_demo_dir: Path, pickcube_demos: Path, control_mode: str
) -> None:
    path = pickcube_demos if control_mode == "pd_joint_delta_pos" else _original(pickcube_demo_dir)
    demo = load_demos(path).trajectories[0]
    env = ManiSkillEnv("PickCube-v1", control_mode=control_mode, max_episode_steps=500)
    try:
        _, info = env.reset(seed=demo.seed)
        for action in demo.actions:
            _obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        assert info["success"], f"replay of seed {demo.seed} did not succeed"
    finally:
        env.close()


def test_reset_to_demo_state_reproduces_the_demo_observation(pickcube_demos: Path) -> None:
    demo = load_demos(pickcube_demos).trajectories[1]
    assert demo.obs is not None
    env = ManiSkillEnv("PickCube-v1", max_episode_steps=500)
    others = np.arange(demo.obs.shape[1]) != PICKCUBE_IS_GRASPED
    try:
        for k in (0, demo.length // 3, 2 * demo.length // 3, demo.length - 1):
            obs, info = env.reset_to_state(demo.seed, demo.env_state(k))
            assert info["elapsed_steps"] == 0
            np.testing.assert_allclose(obs[others], demo.obs[k][others], atol=OBS_ATOL)
            # One step with the demo's action lands near the demo's next observation, the
            # contact flag included. Not exactly: PhysX's contact warm-start cache is not part
            # of the env state, so once the cube is held, velocities differ by up to ~0.01
            # and poses by ~2 mm (measured); before contact the step is exact.
            obs, *_ = env.step(demo.actions[k])
            np.testing.assert_allclose(obs, demo.obs[k + 1], atol=STEP_ATOL)
    finally:
        env.close()


def test_demo_features_are_the_phi_of_restored_states(pickcube_demos: Path) -> None:
    demo = load_demos(pickcube_demos).trajectories[0]
    env = ManiSkillEnv("PickCube-v1")
    try:
        ks = [0, demo.length // 2, demo.length]
        features = env.demo_features(demo.seed, [demo.env_state(k) for k in ks])
        assert features.shape == (3, 6)  # tcp_pos + obj_pos
        for row, k in zip(features, ks, strict=True):
            _, info = env.reset_to_state(demo.seed, demo.env_state(k))
            np.testing.assert_allclose(row, info["position"], atol=1e-6)
    finally:
        env.close()


def test_ppo_kl_target_fits_the_maniskill_demos_in_the_policys_spaces(
    pickcube_demos: Path,
) -> None:
    """ppo_kl works from the same dataset on ManiSkill: state observations, training actions."""
    import torch

    from bidirpen_ray.algorithms.bidir_ppo.target_policy import demo_pairs, fit_target_policy

    env = ManiSkillEnv("PickCube-v1")
    try:
        demos = load_demos(pickcube_demos, env_id="PickCube-v1")
        obs, actions = demo_pairs(demos, 3, env.observation_space, env.action_space)
        assert obs.shape == (sum(t.length for t in demos.trajectories[:3]), 42)
        assert actions.shape == (len(obs), 8)
        policy = fit_target_policy(
            obs, actions, env.action_space, hidden=[64, 64], epochs=300, lr=3e-3, seed=0
        )
        with torch.no_grad():
            mean = policy(torch.as_tensor(obs))[:, :8].numpy()
        # BC beats the constant (mean-action) predictor by far on its own data.
        fit_error = float(np.mean((mean - actions) ** 2))
        constant_error = float(np.mean((actions - actions.mean(0)) ** 2))
        assert fit_error < 0.5 * constant_error
    finally:
        env.close()


def test_failed_plans_are_skipped_and_reported(tmp_path: Path) -> None:
    # PegInsertionSide's solution fails on some seeds; those must not be stored.
    report = generate_demos("PegInsertionSide-v1", 1, tmp_path, max_attempts=8)
    stored = load_demos(report.h5_path, env_id="PegInsertionSide-v1")
    assert stored.seeds == report.saved_seeds
    assert len(report.saved_seeds) == 1
    assert not set(report.failed_seeds) & set(stored.seeds)
    assert report.attempts == len(report.failed_seeds) + 1
    assert all(t.succeeded for t in stored.trajectories)


def test_task_without_solution_lists_the_supported_ones(tmp_path: Path) -> None:
    with pytest.raises(DemoGenerationError, match=r"supported tasks: .*PickCube-v1") as err:
        generate_demos("OpenCabinetDrawer-v1", 1, tmp_path)
    for task in ("PushCube-v1", "StackCube-v1", "PegInsertionSide-v1"):
        assert task in str(err.value)
        assert task in supported_tasks()
    assert not any(tmp_path.iterdir())


def test_existing_demos_are_not_overwritten(pickcube_demo_dir: Path) -> None:
    before = _original(pickcube_demo_dir).read_bytes()
    with pytest.raises(ValueError, match="exists"):
        generate_demos("PickCube-v1", 1, pickcube_demo_dir)
    assert _original(pickcube_demo_dir).read_bytes() == before


def _copy_pair(src: Path, dst_dir: Path) -> Path:
    dst = dst_dir / src.name
    shutil.copy(src, dst)
    shutil.copy(src.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def test_loading_rejects_another_task(pickcube_demos: Path) -> None:
    with pytest.raises(DemoFileError, match=r"env_id is 'PickCube-v1'.*'PushCube-v1'"):
        load_demos(pickcube_demos, env_id="PushCube-v1")


def test_loading_rejects_a_missing_key(pickcube_demos: Path, tmp_path: Path) -> None:
    path = _copy_pair(pickcube_demos, tmp_path)
    meta = json.loads(path.with_suffix(".json").read_text())
    del meta["episodes"][0]["elapsed_steps"]
    path.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(DemoFileError, match=r"\.json: episodes\[0\]: missing key.*elapsed_steps"):
        load_demos(path)


def test_loading_rejects_wrong_shapes(pickcube_demos: Path, tmp_path: Path) -> None:
    path = _copy_pair(pickcube_demos, tmp_path)
    with h5py.File(path, "r+") as f:
        actions = f["traj_0/actions"][()]
        del f["traj_0/actions"]
        f["traj_0/actions"] = actions[:-3]
    with pytest.raises(DemoFileError, match=r"traj_0/actions has shape .*elapsed_steps"):
        load_demos(path)


def test_loading_rejects_missing_env_states(pickcube_demos: Path, tmp_path: Path) -> None:
    path = _copy_pair(pickcube_demos, tmp_path)
    with h5py.File(path, "r+") as f:
        del f["traj_2/env_states"]
    with pytest.raises(DemoFileError, match="traj_2: 'env_states' is missing"):
        load_demos(path)
    # Inspection does not need the states.
    assert load_demos(path, require_env_states=False).summary()["num_trajectories"] >= 3


def test_loading_rejects_a_missing_partner_file(pickcube_demos: Path, tmp_path: Path) -> None:
    lone = tmp_path / "lone.h5"
    shutil.copy(pickcube_demos, lone)
    with pytest.raises(DemoFileError, match=r"lone\.json: file not found"):
        load_demos(lone)


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "bidirpen_ray.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
    )


def test_cli_demos_info_summarises_and_rejects_bad_files(
    pickcube_demos: Path, tmp_path: Path
) -> None:
    proc = _cli("demos", "info", str(pickcube_demos), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "PickCube-v1" in proc.stdout
    assert "pd_joint_delta_pos" in proc.stdout
    bad = _copy_pair(pickcube_demos, tmp_path)
    bad.with_suffix(".json").write_text("{not json")
    proc = _cli("demos", "info", str(bad), cwd=tmp_path)
    assert proc.returncode == 2
    assert "not valid JSON" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_train_with_a_missing_demo_file_is_a_user_error(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.h5"
    proc = _cli(
        "train",
        "--env",
        "PickCube-v1",
        "--variant",
        "penalty_bidirectional",
        "--no-tracking",
        "--set",
        f"env.demos={missing}",
        cwd=tmp_path,
    )
    assert proc.returncode == 2
    assert f"{missing}: file not found" in proc.stderr.replace("\n", "")
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "mlflow.db").exists()


def test_cli_demos_generate_refuses_an_unsupported_task(tmp_path: Path) -> None:
    proc = _cli("demos", "generate", "--env", "OpenCabinetDrawer-v1", "-n", "1", cwd=tmp_path)
    assert proc.returncode == 2
    assert "supported tasks" in proc.stderr
    assert "Traceback" not in proc.stderr
