"""The single bridge from an :class:`ExperimentConfig` to an RLlib ``AlgorithmConfig``.

Everything a trial needs travels inside the returned config (``env_config``), never in closures, so
Tune can search any field and remote EnvRunners rebuild the same env (DESIGN.md "RLlib").
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
from ray.tune.registry import register_env

from bidirpen_ray.algorithms.callbacks import EpisodeOutcomeCallback
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.envs.factory import make_training_env

#: Name under which the training env creator is registered with Ray Tune.
RLLIB_ENV_NAME = "bidirpen-env"


def env_config_for(exp: ExperimentConfig, *, evaluation: bool = False) -> dict[str, Any]:
    """The ``env_config`` dict of a trial.

    Args:
        exp: The experiment.
        evaluation: Build the protocol's evaluation env instead: forward starts only, from the
            task's ordinary initial distribution, no penalty shaping (DESIGN.md protocol).
    """
    env_kwargs: dict[str, Any] = {
        "random_start": exp.env.random_start,
        "min_start_distance": exp.env.min_start_distance,
        "observation": exp.env.observation,
    }
    if exp.env.max_episode_steps is not None:
        env_kwargs["max_episode_steps"] = exp.env.max_episode_steps
    bidirectional = exp.curriculum.bidirectional and not evaluation
    # q_c = λ q_F + (1 − λ) q_R (§III.C): the reverse share is 1 − λ.
    env_kwargs["reverse_probability"] = (
        1.0 - exp.curriculum.forward_fraction if bidirectional else 0.0
    )
    penalty = exp.penalty.model_dump() if exp.penalty.enabled and not evaluation else None
    return {"name": exp.env.name, "env_kwargs": env_kwargs, "penalty": penalty}


def _ppo_config(exp: ExperimentConfig) -> AlgorithmConfig:
    algo = exp.algorithm
    return PPOConfig().training(
        lr=algo.lr,
        gamma=algo.gamma,
        lambda_=algo.gae_lambda,
        train_batch_size_per_learner=algo.train_batch_size,
        minibatch_size=algo.minibatch_size,
        num_epochs=algo.num_epochs,
        entropy_coeff=algo.entropy_coeff,
        clip_param=algo.clip_param,
        vf_loss_coeff=algo.vf_loss_coeff,
    )


#: Algorithm name -> function building its RLlib config (extended by later algorithms).
ALGORITHM_BUILDERS: dict[str, Callable[[ExperimentConfig], AlgorithmConfig]] = {
    "ppo": _ppo_config,
}


def build_algorithm_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """Turn ``exp`` into a ready-to-build RLlib config (new API stack, local-mode friendly)."""
    register_env(RLLIB_ENV_NAME, make_training_env)
    try:
        builder = ALGORITHM_BUILDERS[exp.algorithm.name]
    except KeyError:
        raise ValueError(
            f"unknown algorithm {exp.algorithm.name!r}; allowed: {', '.join(ALGORITHM_BUILDERS)}"
        ) from None
    return (
        builder(exp)
        .environment(RLLIB_ENV_NAME, env_config=env_config_for(exp))
        .env_runners(
            num_env_runners=exp.algorithm.num_env_runners,
            num_envs_per_env_runner=exp.env.num_envs_per_env_runner,
        )
        .learners(num_learners=0)
        .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=list(exp.algorithm.hidden_sizes)))
        .callbacks(EpisodeOutcomeCallback)
        .debugging(seed=exp.seed, log_level="WARN")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )
