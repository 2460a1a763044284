"""``ExperimentConfig`` → :class:`BidirSACConfig` (registered in ``algorithms/registry.py``)."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

from bidirpen_ray.algorithms.bidir_sac.bidir_sac import EPISODE_REPLAY_BUFFER, BidirSACConfig
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.config.specs import learner_config_dict

ConfigT = TypeVar("ConfigT", bound=BidirSACConfig)


def sac_model_config(exp: ExperimentConfig) -> dict[str, Any]:
    """RLlib's default model config with our hidden sizes; linear heads (π logits, Q(s, ·))."""
    base = DefaultModelConfig(
        fcnet_hiddens=list(exp.algorithm.hidden_sizes),
        fcnet_activation="relu",
        head_fcnet_hiddens=[],
    )
    return dataclasses.asdict(base)


def shared_sac_settings(exp: ExperimentConfig, replay_buffer_type: str) -> dict[str, Any]:
    """RLlib's own ``SACConfig.training`` fields from ``exp.algorithm.sac`` and ``gamma`` --
    what every SAC-family config (ours and RLlib's stock one) takes from the experiment, under
    RLlib's names, where RLlib's algorithm and learner read them."""
    sac = exp.algorithm.sac
    return {
        "gamma": exp.algorithm.gamma,
        "actor_lr": sac.actor_lr,
        "critic_lr": sac.critic_lr,
        "alpha_lr": sac.alpha_lr,
        "initial_alpha": sac.initial_alpha,
        "target_entropy": sac.target_entropy,
        "tau": sac.tau,
        "n_step": sac.n_step,
        "train_batch_size_per_learner": sac.train_batch_size,
        "replay_buffer_config": {"type": replay_buffer_type, "capacity": sac.replay_capacity},
        "num_steps_sampled_before_learning_starts": sac.learning_starts,
        "training_intensity": sac.training_intensity,
    }


def sac_training(config: ConfigT, exp: ExperimentConfig) -> ConfigT:
    """Apply ``exp.algorithm.sac`` (§VI.E; paper defaults §V): RLlib's fields from it, the
    section itself whole (``sac_settings``), and the learner's spec."""
    config.training(
        **shared_sac_settings(exp, EPISODE_REPLAY_BUFFER),
        sac_settings=exp.algorithm.sac,
    )
    config.rl_module(model_config=sac_model_config(exp))
    config.learners(learner_config_dict=learner_config_dict(exp))
    return config


def bidir_sac_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """BidirSAC for ``algorithm.name: sac``; the bridge adds env, runners, callbacks, seed."""
    return sac_training(BidirSACConfig(), exp)
