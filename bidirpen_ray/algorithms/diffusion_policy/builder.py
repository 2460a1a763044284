"""``ExperimentConfig`` → :class:`DiffusionPolicyConfig` (registered in ``algorithms/registry``)."""

from __future__ import annotations

import math

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

from bidirpen_ray.algorithms.diffusion_policy.diffusion_policy import DiffusionPolicyConfig
from bidirpen_ray.config.demos import demo_spec_for
from bidirpen_ray.config.learner import learner_config_dict
from bidirpen_ray.config.schema import ExperimentConfig


def diffusion_policy_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """Diffusion Policy for ``algorithm.name: dp`` from ``exp.algorithm.dp``; the bridge adds env,
    runners, callbacks and seed."""
    dp = exp.algorithm.dp
    config = DiffusionPolicyConfig().training(
        obs_horizon=dp.obs_horizon,
        action_horizon=dp.action_horizon,
        prediction_horizon=dp.prediction_horizon,
        num_diffusion_steps=dp.num_diffusion_steps,
        num_inference_steps=dp.num_inference_steps,
        down_dims=list(dp.down_dims),
        step_embed_dim=dp.step_embed_dim,
        kernel_size=dp.kernel_size,
        n_groups=dp.n_groups,
        lr=dp.lr,
        weight_decay=dp.weight_decay,
        train_batch_size_per_learner=dp.batch_size,
        ema_power=dp.ema_power,
        aux_temperature=dp.aux_temperature,
        demos=demo_spec_for(exp),
        num_demos=dp.num_demos,
        self_imitation=dp.self_imitation,
        gradient_steps_per_iteration=dp.gradient_steps_per_iteration,
        rollout_steps_per_iteration=dp.rollout_steps_per_iteration,
        rollout_capacity=dp.rollout_capacity,
        control_mode=exp.env.control_mode,
    )
    # Fragments of about rollout_steps_per_iteration env steps per training step in all.
    envs = exp.env.num_envs_per_env_runner * max(1, exp.algorithm.num_env_runners)
    config.env_runners(
        rollout_fragment_length=max(1, math.ceil(dp.rollout_steps_per_iteration / envs))
    )
    config.learners(learner_config_dict=learner_config_dict(exp))
    return config
