"""``ExperimentConfig`` → :class:`BidirPPOConfig` (registered in ``algorithms/registry.py``)."""

from __future__ import annotations

import dataclasses
from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

from bidirpen_ray.algorithms.bidir_ppo.bidir_ppo import BidirPPOConfig
from bidirpen_ray.algorithms.bidir_ppo.torch.dual_value_ppo_torch_rl_module import (
    ALPHA_KEY,
    INITIAL_LOG_STD_KEY,
)
from bidirpen_ray.config.learner import learner_config_dict
from bidirpen_ray.config.schema import CONTINUOUS_INITIAL_LOG_STD, ExperimentConfig
from bidirpen_ray.envs.registry import get_entry, is_known_env


def resolved_initial_log_std(exp: ExperimentConfig) -> float | None:
    """``algorithm.initial_log_std`` with ``auto`` resolved by the task's action space."""
    value = exp.algorithm.initial_log_std
    if value != "auto":
        return None if value is None else float(value)
    is_known_env(exp.env.name)  # a ManiSkill id outside the table gets its row
    continuous = get_entry(exp.env.name).family == "maniskill"
    return CONTINUOUS_INITIAL_LOG_STD if continuous else None


def model_config_for(exp: ExperimentConfig) -> dict[str, Any]:
    """RLlib's default model config with our hidden sizes, plus α for the dual-value module."""
    initial_log_std = resolved_initial_log_std(exp)
    base = DefaultModelConfig(
        fcnet_hiddens=list(exp.algorithm.hidden_sizes),
        vf_share_layers=exp.algorithm.vf_share_layers,
        free_log_std=initial_log_std is not None,
    )
    return {
        **dataclasses.asdict(base),
        ALPHA_KEY: exp.curriculum.alpha,
        INITIAL_LOG_STD_KEY: initial_log_std,
    }


def ppo_training(config: BidirPPOConfig, exp: ExperimentConfig) -> BidirPPOConfig:
    """Apply the PPO hyper-parameters of ``exp`` and its learner's spec to ``config``."""
    algo = exp.algorithm
    config.training(
        lr=algo.lr,
        gamma=algo.gamma,
        lambda_=algo.gae_lambda,
        train_batch_size_per_learner=algo.train_batch_size,
        minibatch_size=algo.minibatch_size,
        num_epochs=algo.num_epochs,
        entropy_coeff=algo.entropy_coeff,
        clip_param=algo.clip_param,
        vf_loss_coeff=algo.vf_loss_coeff,
        vf_clip_param=algo.vf_clip_param,
        learner_config_dict=learner_config_dict(exp),
    )
    config.rl_module(model_config=model_config_for(exp))
    return config


def bidir_ppo_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """BidirPPO for ``ppo`` (β from the config, default 0) and ``ppo_kl`` (β > 0)."""
    return ppo_training(BidirPPOConfig(), exp)
