"""The penalty connector on episodes whose arrays are read-only, as they arrive from Ray's object
store (remote EnvRunners, remote learners): it shapes them, copying only the reward buffer."""

from __future__ import annotations

import numpy as np
import pytest
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from bidirpen_ray.config import load_config
from bidirpen_ray.connectors import RAW_REWARDS, PenaltyRewardShaping, episode_penalties
from bidirpen_ray.connectors.penalty_reward_shaping import give_writable_rewards
from bidirpen_ray.envs.grid_paths import ACTION_INDEX
from bidirpen_ray.runtime.bridge import env_config_for
from bidirpen_ray.runtime.env_factory import make_training_env

RHO = 0.5
DETOUR = ["down", "down_right", "down_right", "right", "down", "right"]  # §III.D's detour


def detour_episode() -> SingleAgentEpisode:
    exp = load_config(None, ["env.name=GridMaze-5x5-v0", "penalty.enabled=true"])
    env = make_training_env(env_config_for(exp))
    obs, info = env.reset(seed=0, options={"direction": "forward", "start_cell": (0, 0)})
    episode = SingleAgentEpisode(observations=[obs], infos=[info], len_lookback_buffer=0)
    for name in DETOUR:
        obs, reward, terminated, truncated, info = env.step(ACTION_INDEX[name])
        episode.add_env_step(
            obs, ACTION_INDEX[name], float(reward), infos=info, terminated=terminated,
            truncated=truncated,
        )  # fmt: skip
    return episode.to_numpy()


def freeze(episode: SingleAgentEpisode) -> None:
    """Make the episode's arrays read-only, as a zero-copy unpickle from the object store does."""
    for buffer in (episode.observations, episode.actions, episode.rewards):
        buffer.data.setflags(write=False)


def connector() -> PenaltyRewardShaping:
    exp = load_config(None, ["penalty.enabled=true", f"penalty.rho={RHO}"])
    return PenaltyRewardShaping(penalty=exp.penalty.spec())


@pytest.mark.filterwarnings("ignore:.*Casting input x to numpy array")
def test_read_only_episode_is_shaped_and_only_its_rewards_are_copied() -> None:
    episode = detour_episode()
    raw = np.array(episode.get_rewards(), dtype=np.float64)
    penalty = load_config(None, ["penalty.enabled=true", f"penalty.rho={RHO}"]).penalty
    p_t, _ = episode_penalties([episode], penalty.spec())
    freeze(episode)
    observations, actions, rewards = (
        episode.observations.data,
        episode.actions.data,
        episode.rewards.data,
    )
    with pytest.raises(ValueError, match="read-only"):
        episode.set_rewards(new_data=rewards.copy(), at_indices=slice(0, len(episode)))

    connector()(rl_module=None, batch={}, episodes=[episode])

    np.testing.assert_allclose(episode.get_rewards(), raw - RHO * p_t[0], rtol=1e-6)
    assert p_t.sum() > 0  # the detour is penalised, so the rewards did change
    np.testing.assert_array_equal(episode.custom_data[RAW_REWARDS], raw)
    assert episode.rewards.data is not rewards  # the one buffer that had to be copied
    np.testing.assert_array_equal(rewards, raw.astype(rewards.dtype))  # the original untouched
    assert episode.observations.data is observations
    assert episode.actions.data is actions


def test_writable_rewards_are_not_copied() -> None:
    episode = detour_episode()
    before = episode.rewards.data
    assert give_writable_rewards(episode) is False
    assert episode.rewards.data is before
    freeze(episode)
    assert give_writable_rewards(episode) is True
    assert episode.rewards.data.flags.writeable
    np.testing.assert_array_equal(episode.rewards.data, before)
