"""The single bridge from an :class:`ExperimentConfig` to an RLlib ``AlgorithmConfig``.

Everything a trial needs travels inside the returned config (``env_config``), never in closures, so
Tune can search any field and remote EnvRunners rebuild the same env.
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.tune import PlacementGroupFactory
from ray.tune.registry import register_env

from bidirpen_ray.algorithms.callbacks import EpisodeOutcomeCallback
from bidirpen_ray.algorithms.registry import algorithm_builder
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.config.specs import curriculum_spec_for
from bidirpen_ray.curriculum.callback import CURRICULUM_KEY, CurriculumCallback
from bidirpen_ray.envs.penalty_wrapper import PENALTY_KEY
from bidirpen_ray.envs.registry import get_entry, is_known_env
from bidirpen_ray.runtime.env_factory import BATCHED_KEY, make_training_env
from bidirpen_ray.runtime.sampling_path import apply_sampling_path
from bidirpen_ray.specs import CurriculumSpec

#: Name under which the training env creator is registered with Ray Tune.
RLLIB_ENV_NAME = "bidirpen-env"


def env_config_for(exp: ExperimentConfig, *, evaluation: bool = False) -> dict[str, Any]:
    """The ``env_config`` dict of a trial.

    The penalty (a :class:`~bidirpen_ray.specs.PenaltySpec` under ``PENALTY_KEY``) is computed
    inside the env only for off-policy algorithms (each stored transition must carry it) and
    Diffusion Policy (its self-imitation weights read P_total from the episodes' infos);
    on-policy learners compute it from whole episodes instead (``LearnerSpec.penalty``).

    Args:
        exp: The experiment.
        evaluation: Build the protocol's evaluation env instead: forward starts only, from the
            task's ordinary initial distribution, no penalty shaping (§V; docs/method.md
            "Evaluation protocol").
    """
    bidirectional = exp.curriculum.bidirectional and not evaluation
    in_env = exp.entry.takes_penalty_in_env and not evaluation
    penalty = exp.penalty_spec() if in_env else None
    curriculum: CurriculumSpec | None = None
    env_kwargs: dict[str, Any] = {}
    if exp.env.max_episode_steps is not None:
        env_kwargs["max_episode_steps"] = exp.env.max_episode_steps
    maniskill = get_entry(exp.env.name).family == "maniskill"
    if maniskill:
        env_kwargs.update(
            control_mode=exp.env.control_mode,
            reward_mode=exp.env.reward_mode,
            sim_backend=exp.env.sim_backend,
            deviation_features=exp.env.deviation_features,
            # The protocol's evaluation is the task's own episode: it ends on success.
            terminate_on_success=exp.env.terminate_on_success or evaluation,
        )
    else:
        env_kwargs.update(
            random_start=exp.env.random_start,
            min_start_distance=exp.env.min_start_distance,
            observation=exp.env.observation,
        )
    # The curriculum wrapper gives both families their reverse starts (q_c = λ q_F + (1 − λ) q_R,
    # §III.C, applied there only) and ManiSkill tasks their references τ*; the grid computes its
    # own BFS references, so a forward-only grid run needs no wrapper.
    if bidirectional or (maniskill and exp.penalty.enabled and not evaluation):
        curriculum = curriculum_spec_for(exp)
    return {
        "name": exp.env.name,
        "env_kwargs": env_kwargs,
        PENALTY_KEY: penalty,
        CURRICULUM_KEY: curriculum,
        # RLlib's vector entry point builds one batched simulator (runtime.batched_env);
        # evaluation runs single episodes in the driver either way.
        BATCHED_KEY: exp.env.vectorize == "batched" and not evaluation,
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


def build_algorithm_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """Turn ``exp`` into a ready-to-build RLlib config (new API stack, local-mode friendly)."""
    register_env(RLLIB_ENV_NAME, make_training_env)
    is_known_env(exp.env.name)  # adds a row for a ManiSkill id outside the table
    env_config = env_config_for(exp)
    callbacks: list[type] = [EpisodeOutcomeCallback]
    if env_config[CURRICULUM_KEY]:
        callbacks.append(CurriculumCallback)
    config = (
        algorithm_builder(exp.algorithm.name)(exp)
        .environment(RLLIB_ENV_NAME, env_config=env_config)
        .env_runners(
            num_env_runners=exp.algorithm.num_env_runners,
            num_envs_per_env_runner=exp.env.num_envs_per_env_runner,
            gym_env_vectorize_mode=("vector_entry_point" if env_config[BATCHED_KEY] else "sync"),
        )
        .learners(
            num_learners=exp.algorithm.num_learners,
            num_gpus_per_learner=exp.algorithm.num_gpus_per_learner,
        )
        .fault_tolerance(
            restart_failed_env_runners=True,
            delay_between_env_runner_restarts_s=exp.algorithm.env_runner_restart_delay_s,
        )
        .callbacks(callbacks)
        .debugging(seed=exp.seed, log_level="WARN")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )
    return apply_sampling_path(config, exp)
