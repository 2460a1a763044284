"""The single bridge from an :class:`ExperimentConfig` to an RLlib ``AlgorithmConfig``.

Everything a trial needs travels inside the returned config (``env_config``), never in closures, so
Tune can search any field and remote EnvRunners rebuild the same env (DESIGN.md "RLlib").
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.tune.registry import register_env

from bidirpen_ray.algorithms.callbacks import EpisodeOutcomeCallback
from bidirpen_ray.config.schema import OFF_POLICY_ALGORITHMS, ExperimentConfig
from bidirpen_ray.envs.factory import make_training_env

#: Name under which the training env creator is registered with Ray Tune.
RLLIB_ENV_NAME = "bidirpen-env"


def penalty_settings(exp: ExperimentConfig) -> dict[str, Any] | None:
    """The penalty section as plain data with β resolved, or None when the penalty is off."""
    if not exp.penalty.enabled:
        return None
    return {**exp.penalty.model_dump(), "beta": exp.beta}


def env_config_for(exp: ExperimentConfig, *, evaluation: bool = False) -> dict[str, Any]:
    """The ``env_config`` dict of a trial.

    The penalty is computed inside the env only for off-policy algorithms (each stored
    transition must carry it); on-policy learners compute it from whole episodes instead.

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
    in_env = exp.algorithm.name in OFF_POLICY_ALGORITHMS and not evaluation
    penalty = penalty_settings(exp) if in_env else None
    return {"name": exp.env.name, "env_kwargs": env_kwargs, "penalty": penalty}


def learner_settings(exp: ExperimentConfig) -> dict[str, Any]:
    """``learner_config_dict`` of a trial: what learner-side code needs, as plain data."""
    return {
        "penalty": penalty_settings(exp),
        "bidirectional": exp.curriculum.bidirectional,
        "alpha": exp.curriculum.alpha,
        "beta": exp.beta,
        "algorithm": exp.algorithm.model_dump(),
    }


#: Algorithm name -> ``"module:function"`` building its RLlib config from the experiment
#: (training hyper-parameters and RL module). Imported lazily: each pulls in its own RLlib parts.
ALGORITHM_BUILDERS: dict[str, str] = {
    "ppo": "bidirpen_ray.algorithms.bidir_ppo.builder:bidir_ppo_config",
    "ppo_kl": "bidirpen_ray.algorithms.bidir_ppo.builder:bidir_ppo_config",
    "ppo_lagrangian": "bidirpen_ray.algorithms.ppo_lagrangian.builder:ppo_lagrangian_config",
    "sac": "bidirpen_ray.algorithms.bidir_sac.builder:bidir_sac_config",
    "rlpd": "bidirpen_ray.algorithms.bidir_rlpd.builder:bidir_rlpd_config",
}


def algorithm_builder(name: str) -> Callable[[ExperimentConfig], AlgorithmConfig]:
    """The builder registered for ``name``; ``ValueError`` listing the known names otherwise."""
    try:
        target = ALGORITHM_BUILDERS[name]
    except KeyError:
        raise ValueError(
            f"unknown algorithm {name!r}; allowed: {', '.join(ALGORITHM_BUILDERS)}"
        ) from None
    module_name, _, function = target.partition(":")
    builder: Callable[[ExperimentConfig], AlgorithmConfig] = getattr(
        importlib.import_module(module_name), function
    )
    return builder


def build_algorithm_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """Turn ``exp`` into a ready-to-build RLlib config (new API stack, local-mode friendly)."""
    register_env(RLLIB_ENV_NAME, make_training_env)
    return (
        algorithm_builder(exp.algorithm.name)(exp)
        .environment(RLLIB_ENV_NAME, env_config=env_config_for(exp))
        .env_runners(
            num_env_runners=exp.algorithm.num_env_runners,
            num_envs_per_env_runner=exp.env.num_envs_per_env_runner,
        )
        .learners(num_learners=0)
        .callbacks(EpisodeOutcomeCallback)
        .debugging(seed=exp.seed, log_level="WARN")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )
