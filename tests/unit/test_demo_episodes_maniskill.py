"""Demo episodes from ManiSkill demos, on synthetic trajectories (no ManiSkill, §VI.B).

The env is replaced by a fake with the :class:`~bidirpen_ray.envs.demo_state_env.DemoStateEnv`
methods the conversion uses; ``tests/integration/test_rlpd_maniskill_demos.py`` runs the same
code on motion-planning demos and the real simulator.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from bidirpen_ray import info_keys
from bidirpen_ray.algorithms.demo_episodes import demo_episodes_for, maniskill
from bidirpen_ray.algorithms.demo_episodes.maniskill import (
    maniskill_demo_episode,
    maniskill_demo_infos,
    maniskill_episodes_for,
)
from bidirpen_ray.algorithms.demo_episodes.shaping import shaped_episode
from bidirpen_ray.config.schema import PenaltyConfig
from bidirpen_ray.connectors.penalty_reward_shaping import episode_penalties
from bidirpen_ray.demos.maniskill_format import DemoDataset, DemoFileError, DemoTrajectory

TASK = "PickCube-v1"
CONTROLLER = "pd_joint_delta_pos"
OBS_DIM, ACT_DIM, FEAT_DIM = 4, 2, 3
OBS_SPACE = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
ACT_SPACE = spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
H5 = Path("/data/demos/trajectory.state.pd_joint_delta_pos.physx_cpu.h5")
ENV_CONFIG = {"name": TASK, "env_kwargs": {"control_mode": CONTROLLER}}
RHO = 0.5
OFF_REFERENCE = PenaltyConfig(rho=RHO).spec()


def _traj(
    episode_id: int = 0,
    *,
    length: int = 6,
    success_from: int | None = 3,
    terminated: np.ndarray | None = None,
    control_mode: str = CONTROLLER,
    obs_dim: int = OBS_DIM,
    actions: np.ndarray | None = None,
) -> DemoTrajectory:
    rng = np.random.default_rng(episode_id)
    success = np.zeros(length, dtype=bool)
    if success_from is not None:
        success[success_from:] = True
    return DemoTrajectory(
        episode_id=episode_id,
        seed=100 + episode_id,
        control_mode=control_mode,
        actions=(
            rng.uniform(-0.9, 0.9, (length, ACT_DIM)).astype(np.float32)
            if actions is None
            else actions
        ),
        env_states={},
        obs=rng.normal(size=(length + 1, obs_dim)).astype(np.float32),
        success=success,
        terminated=terminated,
    )


def _features(traj: DemoTrajectory) -> np.ndarray:
    return np.random.default_rng(traj.episode_id + 7).normal(size=(traj.length + 1, FEAT_DIM))


def _dataset(*trajectories: DemoTrajectory) -> DemoDataset:
    return DemoDataset(
        h5_path=H5,
        json_path=H5.with_suffix(".json"),
        env_id=TASK,
        env_kwargs={"obs_mode": "state"},
        max_episode_steps=50,
        source_type="motionplanning",
        source_desc=None,
        trajectories=tuple(trajectories),
    )


def _episode(traj: DemoTrajectory, penalty: Any = None) -> Any:
    return maniskill_demo_episode(traj, _features(traj), penalty, OBS_SPACE, ACT_SPACE)


# -- sparse relabelling and the episode's end ------------------------------------------------


def test_rewards_are_the_sparse_success_reward_cut_at_the_first_success() -> None:
    traj = _traj(length=6, success_from=3)
    episode = _episode(traj)
    # ManiSkillEnv terminates on the success after step 3: steps 4 and 5 are not kept.
    assert len(episode) == 4
    assert episode.is_terminated
    assert not episode.is_truncated
    np.testing.assert_array_equal(episode.get_rewards(), [0.0, 0.0, 0.0, 1.0])
    assert traj.obs is not None
    np.testing.assert_array_equal(episode.get_observations(), traj.obs[:5])
    np.testing.assert_array_equal(episode.get_actions(), traj.actions[:4])
    assert episode.get_observations().dtype == np.float32


def test_maniskill_termination_without_success_also_ends_the_episode() -> None:
    terminated = np.array([False, True, True, True, True, True])
    episode = _episode(_traj(length=6, success_from=4, terminated=terminated))
    assert len(episode) == 2
    assert episode.is_terminated
    np.testing.assert_array_equal(episode.get_rewards(), [0.0, 0.0])


def test_a_demo_that_never_succeeds_is_kept_whole_and_truncated() -> None:
    episode = _episode(_traj(length=5, success_from=None))
    assert len(episode) == 5
    assert episode.is_truncated
    assert not episode.is_terminated
    np.testing.assert_array_equal(episode.get_rewards(), np.zeros(5))


def test_infos_follow_the_contract_of_a_forward_episode_from_the_demos_seed() -> None:
    traj = _traj(length=6, success_from=3)
    features = _features(traj)
    infos = maniskill_demo_episode(
        traj, features, None, OBS_SPACE, ACT_SPACE, demo_id=2
    ).get_infos()
    assert len(infos) == 5
    assert [i[info_keys.ELAPSED_STEPS] for i in infos] == [0, 1, 2, 3, 4]
    assert [i[info_keys.SUCCESS] for i in infos] == [False, False, False, False, True]
    for k, info in enumerate(infos):
        np.testing.assert_array_equal(info[info_keys.POSITION], features[k])
        np.testing.assert_array_equal(info[info_keys.REFERENCE_ACTION], traj.actions[k])
        # τ* is the whole demo (all T + 1 states), as the curriculum wrapper reports it.
        np.testing.assert_array_equal(np.asarray(info[info_keys.REFERENCE]), features)
        assert info[info_keys.IS_DEMO]
        assert not info[info_keys.IS_REVERSE]
        assert (info[info_keys.DEMO_ID], info[info_keys.START_INDEX]) == (2, 0)
        assert info[info_keys.RESET_SEED] == traj.seed


def test_reference_action_past_the_demos_end_repeats_its_last_action() -> None:
    traj = _traj(length=4, success_from=3)  # success on the last step: nothing is cut
    infos = maniskill_demo_infos(traj, _features(traj), traj.length, demo_id=0)
    np.testing.assert_array_equal(infos[-1][info_keys.REFERENCE_ACTION], traj.actions[-1])


def test_features_must_have_one_row_per_demo_state() -> None:
    traj = _traj(length=6)
    with pytest.raises(DemoFileError, match=r"φ\(s\) of 6 states given, the demo has 7"):
        maniskill_demo_episode(traj, _features(traj)[:-1], None, OBS_SPACE, ACT_SPACE)


# -- the penalty: the same path as online data -----------------------------------------------


def test_a_demo_that_is_its_own_reference_costs_nothing_off_reference() -> None:
    traj = _traj(length=6, success_from=3)
    episode = _episode(traj, OFF_REFERENCE)
    np.testing.assert_array_equal(episode.get_rewards(), [0.0, 0.0, 0.0, 1.0])
    infos = episode.get_infos()
    assert [i[info_keys.STEP_PENALTY] for i in infos[1:]] == [0.0] * 4
    assert [i[info_keys.RAW_REWARD] for i in infos[1:]] == [0.0, 0.0, 0.0, 1.0]
    assert info_keys.STEP_PENALTY not in infos[0]


def test_shaping_is_episode_penalties_of_the_same_data() -> None:
    # Off its own reference (τ* shifted by 0.1 in every feature, actions off by 0.5 from a*):
    # p_t = ω_F (ω_dev · ‖0.1·1‖₂ + ω_unused · C_unused), r'_t = r_t − ρ p_t (§III.B, §VI.D).
    traj = _traj(length=6, success_from=5)
    features = _features(traj)
    infos = maniskill_demo_infos(traj, features, 6, demo_id=0)
    shifted = tuple(map(tuple, (features + 0.1).tolist()))
    infos = [
        {**i, info_keys.REFERENCE: shifted, info_keys.REFERENCE_ACTION: i["reference_action"] + 0.5}
        for i in infos
    ]
    raw = np.array([0.0] * 5 + [1.0])
    args = (list(traj.obs), infos, list(traj.actions), raw)  # type: ignore[arg-type]
    unshaped = shaped_episode(*args, None, OBS_SPACE, ACT_SPACE, terminated=True)
    shaped = shaped_episode(*args, OFF_REFERENCE, OBS_SPACE, ACT_SPACE, terminated=True)
    p_t = episode_penalties([unshaped], OFF_REFERENCE)[0][0]
    by_hand = 0.5 * (0.7 * 0.1 * np.sqrt(FEAT_DIM) + 0.3 * 1.0)
    np.testing.assert_allclose(p_t, [by_hand] * 6)
    np.testing.assert_allclose(shaped.get_rewards(), raw - RHO * p_t, rtol=1e-6)
    np.testing.assert_allclose([i["penalty"] for i in shaped.get_infos()[1:]], p_t)


def test_coverage_needs_discrete_actions() -> None:
    with pytest.raises(ValueError, match="'coverage' needs a discrete action set"):
        _episode(_traj(), PenaltyConfig(rho=RHO, unused_mode="coverage").spec())


# -- the demo episodes, with a fake training env ----------------------------------------------


#: The fake env's reset observations differ from the recorded obs[0] by this (a contact flag).
RESET_SHIFT = 0.25


class FakeManiSkillEnv(gym.Env[np.ndarray, np.ndarray]):
    """Reset observations, first steps and φ as ManiSkillEnv reports them, from the demos."""

    closed = False

    def __init__(self, demos: DemoDataset, reward_mode: str = "sparse", step_shift: float = 0.0):
        self.control_mode = CONTROLLER
        self.reward_mode = reward_mode
        self.observation_space = OBS_SPACE
        self.action_space = ACT_SPACE
        self._by_seed = {t.seed: t for t in demos.trajectories}
        self._shift = step_shift
        self._traj: DemoTrajectory | None = None
        self.feature_calls = 0
        self.steps = 0

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict]:
        assert seed is not None
        self._traj = self._by_seed[seed]
        assert self._traj.obs is not None
        return self._traj.obs[0] + RESET_SHIFT, {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        assert self._traj is not None
        assert self._traj.obs is not None
        np.testing.assert_array_equal(action, self._traj.actions[0])
        self.steps += 1
        return self._traj.obs[1] + self._shift, 0.0, False, False, {}

    def demo_features(self, seed: int, states: list[Any]) -> np.ndarray:
        self.feature_calls += 1
        traj = self._by_seed[seed]
        assert len(states) == traj.length + 1
        return _features(traj)

    def close(self) -> None:
        FakeManiSkillEnv.closed = True


@pytest.fixture
def fake_env(monkeypatch: pytest.MonkeyPatch) -> Any:
    made: dict[str, Any] = {}

    def install(demos: DemoDataset, **kwargs: Any) -> dict[str, Any]:
        def creator(env_config: Any) -> FakeManiSkillEnv:
            assert env_config is ENV_CONFIG
            made["env"] = FakeManiSkillEnv(demos, **kwargs)
            return made["env"]

        FakeManiSkillEnv.closed = False
        monkeypatch.setattr(maniskill, "env_creator", creator)
        return made

    return install


def _episodes(demos: DemoDataset, num_demos: int = 2, penalty: Any = None) -> Any:
    return demo_episodes_for(demos, num_demos, penalty, OBS_SPACE, ACT_SPACE, ENV_CONFIG)


def test_episodes_hold_the_kept_transitions_of_the_first_demos(fake_env: Any) -> None:
    demos = _dataset(_traj(0, success_from=3), _traj(1, success_from=5), _traj(2))
    made = fake_env(demos)
    episodes = _episodes(demos, 2, OFF_REFERENCE)
    assert sum(len(e) for e in episodes) == 4 + 6
    assert made["env"].feature_calls == 2
    assert made["env"].steps == 2
    assert FakeManiSkillEnv.closed
    rewards = sorted(float(r) for ep in episodes for r in ep.get_rewards())
    assert rewards == [0.0] * 8 + [1.0, 1.0]
    for episode, traj in zip(episodes, demos.trajectories, strict=False):
        observations = episode.get_observations()
        recorded = np.asarray(traj.obs)
        # The first observation is the env's reset observation, the others are as recorded.
        np.testing.assert_array_equal(observations[0], recorded[0] + RESET_SHIFT)
        np.testing.assert_array_equal(observations[1:], recorded[1 : len(episode) + 1])
        np.testing.assert_array_equal(episode.get_infos(3)[info_keys.POSITION], _features(traj)[3])


def test_the_grid_entry_points_serve_maniskill_demos(fake_env: Any) -> None:
    demos = _dataset(_traj(0), _traj(1, success_from=1))
    fake_env(demos)
    with pytest.raises(ValueError, match="need its env_config"):
        demo_episodes_for(demos, 1, None, OBS_SPACE, ACT_SPACE)
    episodes = demo_episodes_for(demos, 2, None, OBS_SPACE, ACT_SPACE, ENV_CONFIG)
    assert [len(e) for e in episodes] == [4, 2]
    assert [e.get_infos(0)[info_keys.DEMO_ID] for e in episodes] == [0, 1]
    assert [
        len(e) for e in demo_episodes_for(demos, 1, None, OBS_SPACE, ACT_SPACE, ENV_CONFIG)
    ] == [4]


def test_controller_mismatch_names_both_controllers_and_the_conversion(fake_env: Any) -> None:
    demos = _dataset(_traj(0), _traj(1, control_mode="pd_joint_pos"))
    fake_env(demos)
    with pytest.raises(DemoFileError) as err:
        _episodes(demos)
    text = str(err.value)
    assert str(demos.json_path) in text
    assert "episodes [1] use control_mode 'pd_joint_pos'" in text
    assert f"training env's controller is '{CONTROLLER}'" in text
    assert f"replay_trajectory --traj-path {H5} -c {CONTROLLER}" in text
    assert f"bidirpen demos generate --control-mode {CONTROLLER}" in text
    assert FakeManiSkillEnv.closed


def test_observation_shape_mismatch_names_file_field_and_shapes(fake_env: Any) -> None:
    demos = _dataset(_traj(0, obs_dim=OBS_DIM + 3))
    fake_env(demos)
    with pytest.raises(DemoFileError, match=rf"{H5}: traj_0/obs holds .* \(7,\).* \(4,\)"):
        _episodes(demos, 1)


def test_actions_outside_the_box_are_refused(fake_env: Any) -> None:
    actions = np.zeros((6, ACT_DIM), dtype=np.float32)
    actions[2, 1] = 1.5
    demos = _dataset(_traj(0, actions=actions))
    fake_env(demos)
    with pytest.raises(
        DemoFileError, match=r"traj_0/actions\[2, 1\] = 1.5 lies outside .*-1.0, 1.0"
    ):
        _episodes(demos, 1)


def test_missing_success_flags_are_refused(fake_env: Any) -> None:
    traj = _traj(0)
    demos = _dataset(
        DemoTrajectory(traj.episode_id, traj.seed, CONTROLLER, traj.actions, {}, obs=traj.obs)
    )
    fake_env(demos)
    with pytest.raises(DemoFileError, match="traj_0/success is missing"):
        _episodes(demos, 1)


def test_a_training_reward_neither_sparse_nor_dense_is_refused(fake_env: Any) -> None:
    """The demos are relabelled with the env's sparse or dense reward (the dense path, which
    steps the real simulator, is tested in tests/integration/test_rlpd_maniskill_demos.py)."""
    demos = _dataset(_traj(0))
    fake_env(demos, reward_mode="normalized_dense")
    with pytest.raises(
        ValueError, match=r"env.reward_mode 'normalized_dense' is not one of \('sparse', 'dense'\)"
    ):
        _episodes(demos, 1)


def test_demos_recorded_with_other_env_settings_are_refused(fake_env: Any) -> None:
    demos = _dataset(_traj(0))
    fake_env(demos, step_shift=1e-3)
    with pytest.raises(
        DemoFileError, match=r"traj_0/obs\[1\] is not what the training env returns .* 0\.001 >"
    ):
        _episodes(demos, 1)
    assert FakeManiSkillEnv.closed


def test_demos_of_another_task_or_too_few_are_refused(fake_env: Any) -> None:
    demos = _dataset(_traj(0))
    fake_env(demos)
    other = {"name": "PushCube-v1", "env_kwargs": {}}
    with pytest.raises(DemoFileError, match=r"'PickCube-v1', but the training env is 'PushCube"):
        maniskill_episodes_for(demos, 1, None, OBS_SPACE, ACT_SPACE, env_config=other)
    with pytest.raises(DemoFileError, match=r"2 demos asked for \(env\.num_demos\)"):
        _episodes(demos, 2)
    with pytest.raises(DemoFileError, match="Box observation and action spaces"):
        maniskill_episodes_for(demos, 1, None, OBS_SPACE, spaces.Discrete(3), env_config=ENV_CONFIG)
