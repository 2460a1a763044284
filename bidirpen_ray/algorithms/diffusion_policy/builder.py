"""``ExperimentConfig`` → :class:`DiffusionPolicyConfig` (registered in ``algorithms/registry``)."""

from __future__ import annotations

import math

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

from bidirpen_ray.algorithms.diffusion_policy.diffusion_policy import DiffusionPolicyConfig
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.config.specs import demo_spec_for, learner_config_dict


def diffusion_policy_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """Diffusion Policy for ``algorithm.name: dp``, handed ``exp.algorithm.dp`` whole; the bridge
    adds env, runners, callbacks and seed."""
    dp = exp.algorithm.dp
    config = DiffusionPolicyConfig().training(
        dp_settings=dp,
        demos=demo_spec_for(exp),
        control_mode=exp.env.control_mode,
        # RLlib's own fields: the learner's optimiser schedule and minibatch size.
        lr=dp.lr,
        train_batch_size_per_learner=dp.batch_size,
    )
    # Fragments of about rollout_steps_per_iteration env steps per training step in all.
    envs = exp.env.num_envs_per_env_runner * max(1, exp.algorithm.num_env_runners)
    config.env_runners(
        rollout_fragment_length=max(1, math.ceil(dp.rollout_steps_per_iteration / envs))
    )
    config.learners(learner_config_dict=learner_config_dict(exp))
    return config
