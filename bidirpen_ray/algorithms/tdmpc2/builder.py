"""``ExperimentConfig`` → :class:`TDMPC2Config` (registered in ``algorithms/registry.py``)."""

from __future__ import annotations

import math

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

from bidirpen_ray.algorithms.tdmpc2.tdmpc2 import TDMPC2Config
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.config.specs import demo_spec_for, learner_config_dict


def tdmpc2_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """TD-MPC2 for ``algorithm.name: tdmpc2``, handed ``exp.algorithm.tdmpc2`` whole; the bridge
    adds env, runners, callbacks and seed. Bidirectional on: two directions of Q heads mixed by
    ``curriculum.alpha``."""
    t = exp.algorithm.tdmpc2
    config = TDMPC2Config().training(
        tdmpc2_settings=t,
        bidirectional=exp.curriculum.bidirectional,
        alpha=exp.curriculum.alpha,
        demos=demo_spec_for(exp) if t.seed_demos else None,
        # RLlib's own fields: the optimisers' schedules, γ and the batch size.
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
