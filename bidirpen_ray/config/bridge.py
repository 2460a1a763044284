"""The single bridge from an :class:`ExperimentConfig` to an RLlib ``AlgorithmConfig``.

Everything a trial needs travels inside the returned config (``env_config``), never in closures, so
Tune can search any field and remote EnvRunners rebuild the same env (DESIGN.md "RLlib").
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.tune import PlacementGroupFactory
from ray.tune.registry import register_env

from bidirpen_ray.algorithms.callbacks import EpisodeOutcomeCallback
from bidirpen_ray.config.schema import OFF_POLICY_ALGORITHMS, ExperimentConfig
from bidirpen_ray.curriculum.callback import CURRICULUM_KEY, CurriculumCallback
from bidirpen_ray.demos.cache import demo_path_for
from bidirpen_ray.envs.factory import make_training_env
from bidirpen_ray.envs.registry import get_entry, is_known_env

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
    bidirectional = exp.curriculum.bidirectional and not evaluation
    in_env = exp.algorithm.name in OFF_POLICY_ALGORITHMS and not evaluation
    penalty = penalty_settings(exp) if in_env else None
    curriculum: dict[str, Any] | None = None
    env_kwargs: dict[str, Any] = {}
    if exp.env.max_episode_steps is not None:
        env_kwargs["max_episode_steps"] = exp.env.max_episode_steps
    if get_entry(exp.env.name).family == "maniskill":
        env_kwargs.update(
            control_mode=exp.env.control_mode,
            reward_mode=exp.env.reward_mode,
            sim_backend=exp.env.sim_backend,
            deviation_features=exp.env.deviation_features,
        )
        # Demos are needed for the references of the penalty and for reverse starts.
        if not evaluation and (exp.penalty.enabled or exp.curriculum.bidirectional):
            curriculum = curriculum_settings(exp)
    else:
        env_kwargs.update(
            random_start=exp.env.random_start,
            min_start_distance=exp.env.min_start_distance,
            observation=exp.env.observation,
        )
        # q_c = λ q_F + (1 − λ) q_R (§III.C): the reverse share is 1 − λ.
        env_kwargs["reverse_probability"] = (
            1.0 - exp.curriculum.forward_fraction if bidirectional else 0.0
        )
    return {
        "name": exp.env.name,
        "env_kwargs": env_kwargs,
        "penalty": penalty,
        CURRICULUM_KEY: curriculum,
    }


def curriculum_settings(exp: ExperimentConfig) -> dict[str, Any]:
    """The curriculum wrapper's settings as plain data (ManiSkill tasks, §III.C)."""
    return {
        "demos": str(demo_path_for(exp)),
        "bidirectional": exp.curriculum.bidirectional,
        "forward_fraction": exp.curriculum.forward_fraction,
        "reverse": exp.curriculum.reverse.model_dump(),
        "forward": exp.curriculum.forward.model_dump(),
        "seed": exp.seed,
    }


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


def trial_resources(exp: ExperimentConfig) -> PlacementGroupFactory:
    """What one run of ``exp`` holds on a Ray cluster, as RLlib itself computes it.

    One bundle for the trial's own process (1 CPU: the driver, with the local EnvRunner and the
    local learner when ``num_env_runners`` / ``num_learners`` are 0), then one bundle per remote
    EnvRunner and per remote learner (1 CPU each). Tune reserves the bundles as one placement
    group, so a trial's EnvRunners and learners may sit on other nodes than its driver.
    """
    config = build_algorithm_config(exp)
    resources = config.algo_class.default_resource_request(config)
    if not isinstance(resources, PlacementGroupFactory):  # old API stack only
        raise TypeError(f"unexpected resource request {resources!r}")
    return resources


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
    is_known_env(exp.env.name)  # adds a row for a ManiSkill id outside the table
    env_config = env_config_for(exp)
    callbacks: list[type] = [EpisodeOutcomeCallback]
    if env_config[CURRICULUM_KEY]:
        callbacks.append(CurriculumCallback)
    return (
        algorithm_builder(exp.algorithm.name)(exp)
        .environment(RLLIB_ENV_NAME, env_config=env_config)
        .env_runners(
            num_env_runners=exp.algorithm.num_env_runners,
            num_envs_per_env_runner=exp.env.num_envs_per_env_runner,
        )
        .learners(num_learners=exp.algorithm.num_learners)
        .callbacks(callbacks)
        .debugging(seed=exp.seed, log_level="WARN")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )
