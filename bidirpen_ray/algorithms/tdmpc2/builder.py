"""``ExperimentConfig`` → :class:`TDMPC2Config` (registered in ``algorithms/registry.py``)."""

from __future__ import annotations

import math

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

from bidirpen_ray.algorithms.tdmpc2.tdmpc2 import TDMPC2Config
from bidirpen_ray.config.demos import demo_spec_for
from bidirpen_ray.config.learner import learner_config_dict
from bidirpen_ray.config.schema import ExperimentConfig


def tdmpc2_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """TD-MPC2 for ``algorithm.name: tdmpc2`` from ``exp.algorithm.tdmpc2``; the bridge adds env,
    runners, callbacks and seed. Bidirectional on: two directions of Q heads mixed by
    ``curriculum.alpha``."""
    t = exp.algorithm.tdmpc2
    config = TDMPC2Config().training(
        model_sizes={
            "latent_dim": t.latent_dim,
            "enc_dim": t.enc_dim,
            "mlp_dim": t.mlp_dim,
            "simnorm_dim": t.simnorm_dim,
            "num_q": t.num_q,
            "num_bins": t.num_bins,
            "activation": t.activation,
        },
        mppi={
            "horizon": t.horizon,
            "iterations": t.iterations,
            "num_samples": t.num_samples,
            "num_elites": t.num_elites,
            "num_pi_trajs": t.num_pi_trajs,
            "temperature": t.temperature,
            "min_std": t.min_std,
            "max_std": t.max_std,
        },
        consistency_coef=t.consistency_coef,
        reward_coef=t.reward_coef,
        value_coef=t.value_coef,
        entropy_coef=t.entropy_coef,
        rho=t.rho,
        enc_lr_scale=t.enc_lr_scale,
        tau=t.tau,
        utd_ratio=t.utd_ratio,
        seed_steps=t.seed_steps,
        buffer_capacity=t.buffer_capacity,
        rollout_steps_per_iteration=t.rollout_steps_per_iteration,
        alpha=exp.curriculum.alpha,
        bidirectional=exp.curriculum.bidirectional,
        demos=demo_spec_for(exp) if t.seed_demos > 0 else None,
        seed_demos=t.seed_demos,
        lr=t.lr,
        gamma=exp.algorithm.gamma,
        train_batch_size_per_learner=t.batch_size,
    )
    # Fragments of about rollout_steps_per_iteration env steps per training step in all.
    envs = exp.env.num_envs_per_env_runner * max(1, exp.algorithm.num_env_runners)
    config.env_runners(
        rollout_fragment_length=max(1, math.ceil(t.rollout_steps_per_iteration / envs))
    )
    config.learners(learner_config_dict=learner_config_dict(exp))
    return config
