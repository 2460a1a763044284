"""``ExperimentConfig`` → :class:`BidirPPOConfig` (registered in ``algorithms/registry.py``).

RLlib's own PPO fields (lr, gamma, λ of GAE, batch sizes, ε, the value loss's coefficient and
clip, the entropy coefficient) go through RLlib's ``.training()``, the network sizes through
RLlib's ``DefaultModelConfig``; the values the dual-value module adds are one
:class:`DualValueSettings` under one ``model_config`` key, and the learner's the run's
:class:`~bidirpen_ray.specs.LearnerSpec`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

from bidirpen_ray.algorithms.bidir_ppo.bidir_ppo import BidirPPOConfig
from bidirpen_ray.algorithms.bidir_ppo.torch.dual_value_ppo_torch_rl_module import (
    DUAL_VALUE_SETTINGS_KEY,
    DualValueSettings,
)
from bidirpen_ray.config.schema import CONTINUOUS_INITIAL_LOG_STD, ExperimentConfig
from bidirpen_ray.config.specs import learner_config_dict
from bidirpen_ray.envs.registry import get_entry, is_known_env


def resolved_initial_log_std(exp: ExperimentConfig) -> float | None:
    """``algorithm.initial_log_std`` with ``auto`` resolved by the task's action space."""
    value = exp.algorithm.initial_log_std
    if value != "auto":
        return None if value is None else float(value)
    is_known_env(exp.env.name)  # a ManiSkill id outside the table gets its row
    continuous = get_entry(exp.env.name).family == "maniskill"
    return CONTINUOUS_INITIAL_LOG_STD if continuous else None


def dual_value_settings_for(exp: ExperimentConfig) -> DualValueSettings:
    """The dual-value module's settings: ``curriculum.alpha`` with bidirectional learning on,
    1 (V_C = V_F, one reward critic) with it off; the resolved initial log σ."""
    alpha = exp.curriculum.alpha if exp.curriculum.bidirectional else 1.0
    return DualValueSettings(alpha=alpha, initial_log_std=resolved_initial_log_std(exp))


def model_config_for(exp: ExperimentConfig) -> dict[str, Any]:
    """RLlib's default model config with our hidden sizes, plus the dual-value settings."""
    settings = dual_value_settings_for(exp)
    base = DefaultModelConfig(
        fcnet_hiddens=list(exp.algorithm.hidden_sizes),
        vf_share_layers=exp.algorithm.vf_share_layers,
        free_log_std=settings.initial_log_std is not None,
    )
    return {**dataclasses.asdict(base), DUAL_VALUE_SETTINGS_KEY: settings}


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
    )
    config.learners(learner_config_dict=learner_config_dict(exp))
    config.rl_module(model_config=model_config_for(exp))
    return config


def bidir_ppo_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """BidirPPO for ``ppo`` (β from the config, default 0) and ``ppo_kl`` (β > 0)."""
    return ppo_training(BidirPPOConfig(), exp)
