"""BidirSAC / BidirRLPD configs: what validation rejects, and what the builders set (no Ray
started; RLlib is only imported)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import pytest
from pydantic import ValidationError

from bidirpen_ray.algorithms.bidir_rlpd import BidirRLPDConfig
from bidirpen_ray.algorithms.bidir_rlpd.builder import bidir_rlpd_config
from bidirpen_ray.algorithms.bidir_rlpd.torch.bidir_rlpd_torch_rl_module import (
    RLPD_SETTINGS_KEY,
    rlpd_settings_from,
)
from bidirpen_ray.algorithms.bidir_sac import BidirSACConfig
from bidirpen_ray.algorithms.bidir_sac.builder import bidir_sac_config
from bidirpen_ray.config import load_config
from bidirpen_ray.config.loader import ConfigError
from bidirpen_ray.config.schema import RLPDConfig, SACConfig
from bidirpen_ray.config.specs import LEARNER_SPEC_KEY, learner_config_dict, learner_spec
from bidirpen_ray.runtime.bridge import env_config_for

#: A LearnerSpec for the bare configs below (validation reads it).
RLPD_LEARNER = learner_config_dict(load_config(None, ["algorithm.name=rlpd"]))


#: The schema's default sections, handed whole to the bare configs below.
SAC = SACConfig()
RLPD = RLPDConfig(demo_fraction=0.0)


def test_prioritized_replay_is_rejected_because_it_drops_infos() -> None:
    config = BidirSACConfig().training(
        sac_settings=SAC, replay_buffer_config={"type": "PrioritizedEpisodeReplayBuffer"}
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
    config = (
        BidirSACConfig()
        .training(sac_settings=SAC)
        .learners(learner_config_dict={"penalty": {"rho": 0.1}})
    )
    with pytest.raises(
        ValueError,
        match=rf"{LEARNER_SPEC_KEY}.*must be a LearnerSpec, got nothing \(.*keys: \['penalty'\]\)",
    ):
        config.validate()


def test_configs_without_their_schema_sections_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match=r"sac_settings must be the experiment's algorithm\.sac"):
        BidirSACConfig().learners(learner_config_dict=RLPD_LEARNER).validate()
    bare_rlpd = (
        BidirRLPDConfig().learners(learner_config_dict=RLPD_LEARNER).training(sac_settings=SAC)
    )
    with pytest.raises(ValueError, match=r"rlpd_settings must be the experiment's algorithm\.rlpd"):
        bare_rlpd.validate()
    with pytest.raises(ValueError, match=RLPD_SETTINGS_KEY):
        rlpd_settings_from({"fcnet_hiddens": [8]})
    assert rlpd_settings_from({RLPD_SETTINGS_KEY: RLPD}) is RLPD


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"critic_ensemble_size": 3, "critic_subset_size": 4}, "critic_subset_size"),
        ({"critic_ensemble_size": 1}, "critic_ensemble_size"),
        ({"demo_fraction": 1.5}, "demo_fraction"),
        ({"utd_ratio": 0}, "utd_ratio"),
        ({"utd_ratio": -0.5}, "utd_ratio"),
        ({"actor_update_every": 0}, "actor_update_every"),
        ({"distill_weight": 1.0, "demo_fraction": 0.0}, "distill_weight"),
    ],
)
def test_the_schema_holds_rlpd_ranges(settings: dict[str, Any], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        RLPDConfig(**settings)


def test_rlpd_refuses_what_the_schema_cannot_see() -> None:
    def rlpd(**training: Any) -> BidirRLPDConfig:
        return (
            BidirRLPDConfig()
            .learners(learner_config_dict=RLPD_LEARNER)
            .training(sac_settings=SAC, **training)
        )

    with pytest.raises(ValueError, match="twin_q"):
        rlpd(rlpd_settings=RLPD, twin_q=True).validate()
    with pytest.raises(ValueError, match="demo_fraction > 0 needs demos"):
        rlpd(rlpd_settings=RLPDConfig(demo_fraction=0.5)).validate()
    # n_step, an RLlib field, is checked by the schema too (where every range lives).
    with pytest.raises(ConfigError, match=r"n_step must be 1"):
        load_config(None, ["algorithm.name=rlpd", "algorithm.sac.n_step=3"])


def test_rlpd_takes_box_actions_and_refuses_other_spaces() -> None:
    def with_actions(space: gym.Space) -> BidirRLPDConfig:
        return (
            BidirRLPDConfig()
            .learners(learner_config_dict=RLPD_LEARNER)
            .training(sac_settings=SAC, rlpd_settings=RLPD)
            .environment(observation_space=gym.spaces.Box(0.0, 1.0, (3,)), action_space=space)
        )

    with_actions(gym.spaces.Box(-1.0, 1.0, (2,))).validate()
    with_actions(gym.spaces.Discrete(4)).validate()
    with pytest.raises(ValueError, match=r"Discrete or Box action spaces, got MultiDiscrete"):
        with_actions(gym.spaces.MultiDiscrete([2, 2])).validate()


def test_builders_hand_the_schema_sections_over_whole() -> None:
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
    assert rlpd.rlpd == exp.algorithm.rlpd
    assert (rlpd.rlpd.critic_ensemble_size, rlpd.rlpd.utd_ratio, rlpd.rlpd.demo_fraction) == (
        4,
        3,
        0.25,
    )
    # The RL module reads the same section back from its model config.
    assert rlpd_settings_from(rlpd.model_config) == exp.algorithm.rlpd
    assert rlpd.sac == exp.algorithm.sac
    assert rlpd.train_batch_size_per_learner == 48
    assert rlpd.sac.policy_penalty is False
    assert learner_spec(rlpd.learner_config_dict).penalty == exp.penalty.spec()
    assert rlpd.replay_buffer_config["type"] == "EpisodeReplayBuffer"
    assert rlpd.fast_transition_sampling
    sac = bidir_sac_config(load_config(None, ["algorithm.name=sac"]))
    assert isinstance(sac, BidirSACConfig)
    assert not isinstance(sac, BidirRLPDConfig)
    assert sac.twin_q
    assert sac.sac.policy_penalty
    assert learner_spec(sac.learner_config_dict).penalty is None
