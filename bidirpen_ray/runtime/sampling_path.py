"""Which connector pipelines an EnvRunner samples through (docs/method.md "Sampling connectors").

``algorithm.sampling_connectors`` picks them: ``lean`` replaces RLlib's default env-to-module
(5 pieces) and module-to-env (7 pieces) pipelines with one piece each
(:class:`~bidirpen_ray.connectors.lean_env_to_module.LatestObservationsToTensor`,
:class:`~bidirpen_ray.connectors.lean_module_to_env.SampleActionsForVectorEnv`), ``rllib`` keeps
RLlib's, and ``auto`` is lean for every algorithm whose RLModule is stateless.

The factories are module-level and picklable: the config travels to remote EnvRunners.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.connectors.lean_env_to_module import LatestObservationsToTensor
from bidirpen_ray.connectors.lean_module_to_env import SampleActionsForVectorEnv


def uses_lean_sampling(exp: ExperimentConfig) -> bool:
    """Whether ``exp``'s EnvRunners take the lean connector path."""
    mode = exp.algorithm.sampling_connectors
    return mode == "lean" or (mode == "auto" and not exp.entry.stateful)


def lean_env_to_module(env: Any = None, spaces: Any = None, device: Any = None) -> Any:
    """RLlib's ``env_to_module_connector`` factory of the lean path."""
    return LatestObservationsToTensor(device=device)


@dataclass(frozen=True)
class LeanModuleToEnv:
    """RLlib's ``module_to_env_connector`` factory of the lean path, with the config's action
    normalisation settings (read once, when the config is built)."""

    normalize_actions: bool
    clip_actions: bool

    def __call__(self, env: Any = None, spaces: Any = None) -> Any:
        return SampleActionsForVectorEnv(
            normalize_actions=self.normalize_actions, clip_actions=self.clip_actions
        )


def apply_sampling_path(config: AlgorithmConfig, exp: ExperimentConfig) -> AlgorithmConfig:
    """Set ``config``'s EnvRunner connector pipelines as ``exp`` asks (in place; returned)."""
    if not uses_lean_sampling(exp):
        return config
    return config.env_runners(
        env_to_module_connector=lean_env_to_module,
        add_default_connectors_to_env_to_module_pipeline=False,
        module_to_env_connector=LeanModuleToEnv(
            normalize_actions=config.normalize_actions, clip_actions=config.clip_actions
        ),
        add_default_connectors_to_module_to_env_pipeline=False,
    )
