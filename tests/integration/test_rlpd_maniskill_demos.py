"""RLPD's offline demo episodes from motion-planning demos, against the real CPU simulator (§VI.B).

Needs ManiSkill with a working Vulkan device (`bash scripts/setup.sh --maniskill`). Two PushCube-v1
demos are planned and converted to ``pd_joint_delta_pos`` here (~15 s); PickCube-v1 uses the
session's demo fixture. Each demo episode is then replayed in the training env from its seed:
its observations, φ(s), rewards and end must be the env's own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("mani_skill")

from bidirpen_ray import info_keys
from bidirpen_ray.algorithms.demo_episodes import demo_episodes_for
from bidirpen_ray.config.schema import PenaltyConfig
from bidirpen_ray.demos.maniskill_format import DemoFileError, load_demos
from bidirpen_ray.demos.motion_planning import generate_demos
from bidirpen_ray.envs.registry import env_creator

CONTROLLER = "pd_joint_delta_pos"
PENALTY = PenaltyConfig(rho=0.5).spec()


@pytest.fixture(scope="module")
def pushcube_demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    report = generate_demos(
        "PushCube-v1", 2, tmp_path_factory.mktemp("pushcube"), control_mode=CONTROLLER
    )
    assert report.converted_path is not None
    assert report.converted_count == 2
    return report.converted_path


def _env_config(task: str) -> dict[str, Any]:
    return {"name": task, "env_kwargs": {"control_mode": CONTROLLER, "reward_mode": "sparse"}}


def _fresh_env(task: str) -> Any:
    config = _env_config(task)
    return env_creator({**config, "env_kwargs": {**config["env_kwargs"], "max_episode_steps": 500}})


@pytest.mark.parametrize("task", ["PushCube-v1", "PickCube-v1"])
def test_demo_episodes_are_what_the_training_env_returns(
    task: str, request: pytest.FixtureRequest
) -> None:
    path = request.getfixturevalue("pushcube_demos" if task == "PushCube-v1" else "pickcube_demos")
    demos = load_demos(path, env_id=task)
    env = _fresh_env(task)
    try:
        made = demo_episodes_for(
            demos, 2, PENALTY, env.observation_space, env.action_space, _env_config(task)
        )
        episodes = sorted(made, key=lambda e: e.get_infos(0)[info_keys.DEMO_ID])
        # Cut after the first success (the env terminates there).
        first_success = [np.flatnonzero(np.asarray(t.success))[0] for t in demos.trajectories[:2]]
        assert [len(e) for e in episodes] == [int(k) + 1 for k in first_success]
        # obs[0] is the env's reset observation (all resets before any step: no stale contacts).
        for episode, traj in zip(episodes, demos.trajectories, strict=False):
            np.testing.assert_array_equal(env.reset(seed=traj.seed)[0], episode.get_observations(0))
    finally:
        env.close()
    # Replayed in file order from a fresh env (the recording's history: ManiSkill's CPU sim
    # carries contact state across resets), the env returns the episodes' observations. Measured
    # max abs difference: 0 in a process of its own, up to 1.1e-5 (joint velocities) in this
    # test session; each demo in a fresh env of its own drifts by up to 0.008 (PickCube) and
    # 0.18 (PushCube) once contacts begin, while a misaligned or reordered observation is off by
    # far more than the 1e-3 allowed.
    env = _fresh_env(task)
    try:
        for episode, traj in zip(episodes, demos.trajectories, strict=False):
            rewards = episode.get_rewards()
            np.testing.assert_array_equal(rewards[:-1], 0.0)
            assert rewards[-1] == 1.0
            assert episode.is_terminated
            # The demo is its own reference: no penalty under off_reference.
            assert all(i[info_keys.STEP_PENALTY] == 0.0 for i in episode.get_infos()[1:])
            env.reset(seed=traj.seed)
            for t, action in enumerate(episode.get_actions()):
                obs, reward, terminated, _, info = env.step(action)
                np.testing.assert_allclose(obs, episode.get_observations(t + 1), rtol=0, atol=1e-3)
                np.testing.assert_allclose(
                    info[info_keys.POSITION],
                    episode.get_infos(t + 1)[info_keys.POSITION],
                    rtol=0,
                    atol=1e-3,
                )
                assert reward == rewards[t]
                assert terminated == (t == len(episode) - 1)
    finally:
        env.close()


def test_demos_of_another_controller_are_refused_by_the_real_env(pickcube_demo_dir: Path) -> None:
    original = pickcube_demo_dir / "PickCube-v1" / "motionplanning" / "trajectory.h5"
    demos = load_demos(original, env_id="PickCube-v1")
    config = _env_config("PickCube-v1")
    env = env_creator(config)
    try:
        spaces = (env.observation_space, env.action_space)
    finally:
        env.close()
    with pytest.raises(DemoFileError, match=r"'pd_joint_pos', but the training env's controller"):
        demo_episodes_for(demos, 1, None, *spaces, config)


def _dense_config(terminate_on_success: bool) -> dict[str, Any]:
    kwargs = {
        "control_mode": CONTROLLER,
        "reward_mode": "dense",
        "terminate_on_success": terminate_on_success,
    }
    return {"name": "PushCube-v1", "env_kwargs": kwargs}


@pytest.mark.parametrize("terminate_on_success", [True, False])
def test_dense_demo_rewards_and_ends_are_the_envs_own(
    pushcube_demos: Path, terminate_on_success: bool
) -> None:
    """With the dense reward each demo transition keeps the env's own reward (stepped from
    the recorded state); the episode ends where the env would: at the first success, or at the
    demo's end (truncated) when the env does not terminate on success."""
    demos = load_demos(pushcube_demos, env_id="PushCube-v1")
    config = _dense_config(terminate_on_success)
    env = env_creator(config)
    try:
        spaces = (env.observation_space, env.action_space)
    finally:
        env.close()
    episodes = sorted(
        demo_episodes_for(demos, 2, None, *spaces, config),
        key=lambda e: e.get_infos(0)[info_keys.DEMO_ID],
    )
    trajectories = demos.trajectories[:2]
    if terminate_on_success:
        first_success = [int(np.flatnonzero(np.asarray(t.success))[0]) for t in trajectories]
        assert [len(e) for e in episodes] == [k + 1 for k in first_success]
        assert all(e.is_terminated for e in episodes)
    else:
        assert [len(e) for e in episodes] == [t.length for t in trajectories]
        assert all(e.is_truncated and not e.is_terminated for e in episodes)
    # Replayed in file order from a fresh env (the recording's history, see the test above),
    # the env's dense rewards are the episodes' (the sparse relabelling would give 0 / 1).
    fresh = env_creator(
        {**config, "env_kwargs": {**config["env_kwargs"], "max_episode_steps": 500}}
    )
    try:
        for episode, traj in zip(episodes, trajectories, strict=False):
            rewards = np.asarray(episode.get_rewards(), dtype=np.float64)
            assert not np.isin(rewards, [0.0, 1.0]).all()
            fresh.reset(seed=traj.seed)
            replayed = [float(fresh.step(a)[1]) for a in episode.get_actions()]
            np.testing.assert_allclose(rewards, replayed, rtol=0, atol=1e-3)
    finally:
        fresh.close()
