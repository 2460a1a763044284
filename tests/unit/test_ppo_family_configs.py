"""BidirPPO / PPO-Lagrangian configs: each schema setting reaches the learner and the RL module
once, whole, and a config built without them is refused (no Ray started; RLlib only imported)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.core.rl_module.rl_module import RLModuleSpec

from bidirpen_ray.algorithms.bidir_ppo import BidirPPOConfig
from bidirpen_ray.algorithms.bidir_ppo.builder import bidir_ppo_config
from bidirpen_ray.algorithms.bidir_ppo.torch.dual_value_ppo_torch_rl_module import (
    DUAL_VALUE_SETTINGS_KEY,
    DualValuePPOTorchRLModule,
    DualValueSettings,
    dual_value_settings,
)
from bidirpen_ray.algorithms.ppo_lagrangian.builder import ppo_lagrangian_config
from bidirpen_ray.algorithms.ppo_lagrangian.ppo_lagrangian import (
    PPOLagrangianConfig,
    lagrangian_settings,
)
from bidirpen_ray.algorithms.ppo_lagrangian.torch.ppo_lagrangian_torch_rl_module import (
    LAGRANGIAN_SETTINGS_KEY,
    PPOLagrangianTorchRLModule,
    lagrangian_module_settings,
)
from bidirpen_ray.config import load_config
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.config.specs import learner_config_dict

GRID_OBS = gym.spaces.Box(0.0, 1.0, (4,), np.float32)


def grid(*overrides: str) -> ExperimentConfig:
    return load_config(None, ["env.name=GridMaze-5x5-v0", *overrides])


def build_module(spec: RLModuleSpec, model_config: dict[str, object]) -> object:
    spec.observation_space = GRID_OBS
    spec.action_space = gym.spaces.Discrete(8)
    spec.model_config = model_config
    return spec.build()


def test_dual_value_settings_carry_alpha_and_the_resolved_log_std() -> None:
    exp = grid("curriculum.bidirectional=true", "curriculum.alpha=0.3")
    config = bidir_ppo_config(exp)
    assert dual_value_settings(config.model_config) == DualValueSettings(
        alpha=0.3,
        initial_log_std=None,  # `auto` on the grid's discrete actions: RLlib's init
    )
    module = build_module(config.get_default_rl_module_spec(), config.model_config)
    assert isinstance(module, DualValuePPOTorchRLModule)
    assert module.alpha == 0.3


def test_one_reward_critic_without_bidirectional_learning() -> None:
    config = bidir_ppo_config(grid("curriculum.bidirectional=false", "curriculum.alpha=0.3"))
    assert dual_value_settings(config.model_config).alpha == 1.0
    assert config.get_default_rl_module_spec().module_class is not DualValuePPOTorchRLModule


def test_ppo_settings_go_through_rllib_training_fields() -> None:
    exp = grid(
        "algorithm.clip_param=0.3", "algorithm.vf_clip_param=5.0", "algorithm.gae_lambda=0.9"
    )
    config = bidir_ppo_config(exp)
    assert (config.clip_param, config.vf_clip_param, config.lambda_) == (0.3, 5.0, 0.9)


def test_a_module_without_its_settings_is_refused() -> None:
    config = BidirPPOConfig().learners(learner_config_dict=learner_config_dict(grid()))
    with pytest.raises(ValueError, match=f"{DUAL_VALUE_SETTINGS_KEY}.*DualValueSettings"):
        config.validate()
    with pytest.raises(ValueError, match="DualValueSettings"):
        dual_value_settings({DUAL_VALUE_SETTINGS_KEY: {"alpha": 0.5}})


def test_lagrangian_section_reaches_learner_and_module_whole() -> None:
    exp = grid(
        "algorithm.name=ppo_lagrangian",
        "algorithm.lagrangian.initial_multiplier=0.7",
        "algorithm.lagrangian.cost_limit=2.0",
    )
    config = ppo_lagrangian_config(exp)
    assert isinstance(config, PPOLagrangianConfig)
    assert lagrangian_settings(config) is exp.algorithm.lagrangian
    assert lagrangian_module_settings(config.model_config) is exp.algorithm.lagrangian
    module = build_module(config.get_default_rl_module_spec(), config.model_config)
    assert isinstance(module, PPOLagrangianTorchRLModule)
    assert float(module.lagrange_multiplier) == pytest.approx(0.7)
    assert module.lagrange_multiplier.dtype == torch.float32
    # Bidirectional learning is off by default: one reward critic, V_C = V_F.
    assert module.alpha == 1.0


def test_lagrangian_config_without_its_section_is_refused() -> None:
    config = ppo_lagrangian_config(grid("algorithm.name=ppo_lagrangian"))
    assert isinstance(config, PPOLagrangianConfig)
    config.lagrangian_settings = None
    with pytest.raises(ValueError, match="lagrangian_settings must be"):
        config.validate()
    with pytest.raises(ValueError, match=f"{LAGRANGIAN_SETTINGS_KEY}.*LagrangianConfig"):
        lagrangian_module_settings({})
