"""``ExperimentConfig`` → :class:`PPOLagrangianConfig` (see ``algorithms/registry.py``)."""

from __future__ import annotations

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

from bidirpen_ray.algorithms.bidir_ppo.builder import model_config_for, ppo_training
from bidirpen_ray.algorithms.ppo_lagrangian.ppo_lagrangian import PPOLagrangianConfig
from bidirpen_ray.algorithms.ppo_lagrangian.torch.ppo_lagrangian_torch_rl_module import (
    LAGRANGIAN_SETTINGS_KEY,
)
from bidirpen_ray.config.schema import ExperimentConfig


def ppo_lagrangian_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """BidirPPO's training settings, and ``algorithm.lagrangian`` whole for the learner and the
    module (which always has the dual-value heads: with bidirectional learning off, α = 1)."""
    config = ppo_training(PPOLagrangianConfig(), exp)
    config.lagrangian_settings = exp.algorithm.lagrangian
    config.rl_module(
        model_config={**model_config_for(exp), LAGRANGIAN_SETTINGS_KEY: exp.algorithm.lagrangian}
    )
    return config
