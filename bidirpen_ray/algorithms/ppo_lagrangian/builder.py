"""``ExperimentConfig`` → :class:`PPOLagrangianConfig` (see ``algorithms/registry.py``)."""

from __future__ import annotations

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

from bidirpen_ray.algorithms.bidir_ppo.builder import model_config_for, ppo_training
from bidirpen_ray.algorithms.bidir_ppo.torch.dual_value_ppo_torch_rl_module import ALPHA_KEY
from bidirpen_ray.algorithms.ppo_lagrangian.ppo_lagrangian import PPOLagrangianConfig
from bidirpen_ray.algorithms.ppo_lagrangian.torch.ppo_lagrangian_torch_rl_module import (
    INITIAL_MULTIPLIER_KEY,
)
from bidirpen_ray.config.schema import ExperimentConfig


def ppo_lagrangian_config(exp: ExperimentConfig) -> AlgorithmConfig:
    config = ppo_training(PPOLagrangianConfig(), exp)
    model_config = model_config_for(exp)
    # One reward critic when bidirectional learning is off: V_C = V_F (α = 1), V_R unused.
    if not exp.curriculum.bidirectional:
        model_config[ALPHA_KEY] = 1.0
    model_config[INITIAL_MULTIPLIER_KEY] = exp.algorithm.lagrangian.initial_multiplier
    config.rl_module(model_config=model_config)
    return config
