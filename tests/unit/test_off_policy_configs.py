"""BidirSAC / BidirRLPD configs: what validation rejects, and what the builders set (no Ray
started; RLlib is only imported)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import pytest

from bidirpen_ray.algorithms.bidir_rlpd import BidirRLPDConfig
from bidirpen_ray.algorithms.bidir_rlpd.builder import bidir_rlpd_config
from bidirpen_ray.algorithms.bidir_sac import BidirSACConfig
from bidirpen_ray.algorithms.bidir_sac.builder import bidir_sac_config
from bidirpen_ray.config import load_config
from bidirpen_ray.config.learner import LEARNER_SPEC_KEY, learner_config_dict, learner_spec
from bidirpen_ray.runtime.bridge import env_config_for

#: A LearnerSpec for the bare configs below (validation reads it).
RLPD_LEARNER = learner_config_dict(load_config(None, ["algorithm.name=rlpd"]))


def test_prioritized_replay_is_rejected_because_it_drops_infos() -> None:
    config = BidirSACConfig().training(
        replay_buffer_config={"type": "PrioritizedEpisodeReplayBuffer"}
    )
    with pytest.raises(ValueError, match="EpisodeReplayBuffer"):
        config.validate()


def test_learner_and_env_penalties_must_agree() -> None:
    exp = load_config(None, ["algorithm.name=sac", "penalty.enabled=true"])
    env_config: dict[str, Any] = {**env_config_for(exp), "penalty": None}
    config = bidir_sac_config(exp).environment("bidirpen-env", env_config=env_config)
    with pytest.raises(ValueError, match="differs"):
        config.validate()


def test_learner_settings_without_a_learner_spec_are_rejected() -> None:
    config = BidirSACConfig().learners(learner_config_dict={"penalty": {"rho": 0.1}})
    with pytest.raises(
        ValueError, match=f"{LEARNER_SPEC_KEY}.*must be a LearnerSpec, got NoneType"
    ):
        config.validate()


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"critic_ensemble_size": 3, "critic_subset_size": 4}, "critic_subset_size"),
        ({"critic_ensemble_size": 1}, "critic_ensemble_size"),
        ({"demo_fraction": 1.5}, "demo_fraction"),
        ({"utd_ratio": 0}, "utd_ratio"),
        ({"utd_ratio": -0.5}, "utd_ratio"),
        ({"actor_update_every": 0}, "actor_update_every"),
        ({"n_step": 3}, "n_step must be 1"),
        ({"twin_q": True}, "twin_q"),
    ],
)
def test_rlpd_rejects_bad_settings(settings: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        BidirRLPDConfig().learners(learner_config_dict=RLPD_LEARNER).training(**settings).validate()


def test_rlpd_takes_box_actions_and_refuses_other_spaces() -> None:
    def with_actions(space: gym.Space) -> BidirRLPDConfig:
        return (
            BidirRLPDConfig()
            .learners(learner_config_dict=RLPD_LEARNER)
            .training(demo_fraction=0.0)
            .environment(observation_space=gym.spaces.Box(0.0, 1.0, (3,)), action_space=space)
        )

    with_actions(gym.spaces.Box(-1.0, 1.0, (2,))).validate()
    with_actions(gym.spaces.Discrete(4)).validate()
    with pytest.raises(ValueError, match=r"Discrete or Box action spaces, got MultiDiscrete"):
        with_actions(gym.spaces.MultiDiscrete([2, 2])).validate()


def test_builders_carry_the_experiment() -> None:
    exp = load_config(
        None,
        [
            "algorithm.name=rlpd",
            "penalty.enabled=true",
            "algorithm.sac.policy_penalty=false",
            "algorithm.sac.train_batch_size=48",
            "algorithm.rlpd.critic_ensemble_size=4",
            "algorithm.rlpd.utd_ratio=3",
            "algorithm.rlpd.demo_fraction=0.25",
        ],
    )
    rlpd = bidir_rlpd_config(exp)
    assert isinstance(rlpd, BidirRLPDConfig)
    assert (rlpd.critic_ensemble_size, rlpd.utd_ratio, rlpd.demo_fraction) == (4, 3, 0.25)
    assert rlpd.model_config["critic_ensemble_size"] == 4
    assert rlpd.train_batch_size_per_learner == 48
    assert rlpd.policy_penalty is False
    assert learner_spec(rlpd.learner_config_dict).penalty == exp.penalty.spec()
    assert rlpd.replay_buffer_config["type"] == "EpisodeReplayBuffer"
    assert rlpd.fast_transition_sampling
    sac = bidir_sac_config(load_config(None, ["algorithm.name=sac"]))
    assert isinstance(sac, BidirSACConfig)
    assert not isinstance(sac, BidirRLPDConfig)
    assert sac.twin_q
    assert sac.policy_penalty
    assert learner_spec(sac.learner_config_dict).penalty is None
