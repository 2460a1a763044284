"""ManiSkill3 adapter: spaces, seeding, the info contract, the feature table (CPU sim).

Needs ManiSkill with a working Vulkan device (lavapipe on machines without a GPU:
`bash scripts/setup.sh --maniskill`). Every env here is PickCube-v1 on the CPU backend; the first
build takes ~5 s.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

pytest.importorskip("mani_skill")

from bidirpen_ray import info_keys
from bidirpen_ray.envs.maniskill import (
    DEFAULT_DEVIATION_FEATURES,
    DEVIATION_FEATURES,
    EntityPosition,
    ManiSkillEnv,
    feature_table,
    resolve_features,
)
from bidirpen_ray.envs.vulkan import INSTALL_COMMAND, VulkanUnavailableError

TASK = "PickCube-v1"
FEATURES = ["tcp_pos", "obj_pos", "goal_pos"]


@pytest.fixture(scope="module")
def env() -> Iterator[ManiSkillEnv]:
    built = ManiSkillEnv(TASK, deviation_features=FEATURES)
    yield built
    built.close()


def test_spaces_and_env_checker(env: ManiSkillEnv) -> None:
    assert env.observation_space.shape == (42,)
    assert env.observation_space.dtype == np.float32
    assert env.action_space.shape == (8,)  # pd_joint_delta_pos: 7 joints + gripper
    assert env.action_space.dtype == np.float32
    assert env.max_episode_steps == 50  # PickCube's registered horizon
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Box observation space (min|max)imum")
        check_env(env, skip_render_check=True)


def test_seeded_resets_reproduce(env: ManiSkillEnv) -> None:
    first, info = env.reset(seed=7)
    again, _ = env.reset(seed=7)
    other, _ = env.reset(seed=8)
    assert first.dtype == np.float32
    assert first.shape == (42,)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    assert info[info_keys.SUCCESS] is False
    assert info[info_keys.IS_REVERSE] is False
    assert info[info_keys.ELAPSED_STEPS] == 0


def test_random_steps_keep_the_info_contract(env: ManiSkillEnv) -> None:
    env.reset(seed=0)
    env.action_space.seed(0)
    for k in range(1, 21):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.dtype == np.float32
        assert obs.shape == (42,)
        assert np.all(np.isfinite(obs))
        assert isinstance(info[info_keys.SUCCESS], bool)
        assert isinstance(terminated, bool)
        assert isinstance(truncated, bool)
        assert isinstance(reward, float)
        assert reward == (1.0 if info[info_keys.SUCCESS] else 0.0)  # sparse
        assert info[info_keys.IS_REVERSE] is False
        assert info[info_keys.ELAPSED_STEPS] == k
        position = info[info_keys.POSITION]
        assert position.dtype == np.float64
        assert position.shape == (9,)
        assert np.all(np.isfinite(position))
        if terminated or truncated:
            break


def test_deviation_features_read_the_scene(env: ManiSkillEnv) -> None:
    _, info = env.reset(seed=1)
    base = env.base_env
    expected = np.concatenate(
        [
            base.agent.tcp.pose.p.numpy()[0],
            base.cube.pose.p.numpy()[0],
            base.goal_site.pose.p.numpy()[0],
        ]
    )
    np.testing.assert_allclose(info[info_keys.POSITION], expected)
    assert env.feature_names == tuple(FEATURES)
    assert env.feature_dims == (3, 3, 3)


@pytest.mark.parametrize("task", sorted(DEVIATION_FEATURES))
def test_direct_entity_reads_equal_maniskills_pose_structs(task: str) -> None:
    """φ(s)'s CPU fast path (SAPIEN entity poses) gives ManiSkill's struct values, exactly."""
    table = feature_table(task)
    fast = [name for name, getter in table.items() if isinstance(getter, EntityPosition)]
    assert "tcp_pos" in fast, fast
    assert len(fast) >= 2, fast
    built = ManiSkillEnv(task, deviation_features=fast)
    try:
        rng = np.random.default_rng(0)
        for seed in (0, 1):
            built.reset(seed=seed)
            for step in range(6):
                expected = np.concatenate(
                    [table[name](built.base_env).numpy().reshape(-1) for name in fast]
                )
                np.testing.assert_array_equal(built.position(), expected, f"{seed}/{step}")
                built.step(rng.uniform(-1, 1, built.action_space.shape).astype(np.float32))
    finally:
        built.close()


def test_unknown_feature_is_rejected_with_the_valid_names() -> None:
    with pytest.raises(ValueError, match=r"valid: \[.*'goal_pos'.*'obj_pos'.*'tcp_pos'"):
        ManiSkillEnv(TASK, deviation_features=["tcp_pos", "nope"])
    with pytest.raises(ValueError, match="list of names"):
        resolve_features(TASK, "tcp_pos")
    assert set(DEVIATION_FEATURES[TASK]) <= set(feature_table(TASK))
    assert resolve_features(TASK, None) == DEFAULT_DEVIATION_FEATURES[TASK]


def test_bad_settings_are_rejected() -> None:
    import torch

    with pytest.raises(ValueError, match="reward_mode"):
        ManiSkillEnv(TASK, reward_mode="normalized_dense")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown ManiSkill task"):
        ManiSkillEnv("NoSuchTask-v0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA"):
            ManiSkillEnv(TASK, sim_backend="gpu")


def test_vulkan_failure_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    from mani_skill.utils.registration import REGISTERED_ENVS

    def fail(**_: object) -> None:
        raise RuntimeError("vk::createInstanceUnique: ErrorIncompatibleDriver")

    monkeypatch.setattr(REGISTERED_ENVS[TASK], "make", fail)
    with pytest.raises(VulkanUnavailableError, match=re.escape(INSTALL_COMMAND)) as raised:
        ManiSkillEnv(TASK)
    assert "ErrorIncompatibleDriver" in str(raised.value)


def test_truncation_and_dense_reward() -> None:
    env = ManiSkillEnv(TASK, max_episode_steps=5, reward_mode="dense")
    try:
        env.reset(seed=0)
        rewards = []
        for _ in range(5):
            _, reward, terminated, truncated, _ = env.step(np.zeros(8, dtype=np.float32))
            rewards.append(reward)
        assert truncated
        assert not terminated
        assert all(np.isfinite(rewards))
        assert any(r != 0.0 for r in rewards)  # dense: reaching reward is positive
    finally:
        env.close()


@pytest.mark.parametrize("terminate_on_success", [True, False])
def test_success_ends_the_episode_only_when_asked(
    pickcube_demos: Path, terminate_on_success: bool
) -> None:
    """From a demo's solved final state, standing still stays solved: the episode ends there by
    default and runs on with ``terminate_on_success=False``; on the batched source alike."""
    from bidirpen_ray.demos.maniskill_format import load_demos
    from bidirpen_ray.envs.batched import ManiSkillBatchSource

    demo = load_demos(pickcube_demos).trajectories[0]
    env = ManiSkillEnv("PickCube-v1", terminate_on_success=terminate_on_success)
    batch = ManiSkillBatchSource(
        "PickCube-v1", num_envs=1, sim_backend="cpu", terminate_on_success=terminate_on_success
    )
    try:
        _, info = env.reset_to_state(demo.seed, demo.env_state(demo.length))
        batch.reset([0], [demo.seed], [demo.env_state(demo.length)])
        assert info[info_keys.SUCCESS] is True
        still = np.zeros(env.action_space.shape, dtype=np.float32)
        _, reward, terminated, truncated, info = env.step(still)
        stepped = batch.step(still[None], held=np.zeros(1, dtype=bool))
        assert info[info_keys.SUCCESS] is True
        assert reward == 1.0
        assert (terminated, truncated) == (terminate_on_success, False)
        assert bool(stepped.terminated[0]) is terminate_on_success
        assert stepped.infos[0][info_keys.SUCCESS] is True
    finally:
        env.close()
        batch.close()


def test_the_evaluation_env_ends_on_success_whatever_training_does() -> None:
    from bidirpen_ray.config import load_config
    from bidirpen_ray.runtime.bridge import env_config_for

    exp = load_config(None, ["env.name=PickCube-v1", "env.terminate_on_success=false"])
    assert env_config_for(exp)["env_kwargs"]["terminate_on_success"] is False
    assert env_config_for(exp, evaluation=True)["env_kwargs"]["terminate_on_success"] is True
