"""Build the env of a trial from its ``env_config`` (the RLlib env creator).

``env_config`` is the dict made by :func:`bidirpen_ray.runtime.bridge.env_config_for`:
``{"name": str, "env_kwargs": dict, "penalty": PenaltySpec | None, "curriculum": CurriculumSpec |
None}`` (:mod:`bidirpen_ray.specs`: frozen, pickled by value), so remote EnvRunners rebuild the
same env. Wrapping order: the task, then the curriculum's reset wrapper (ManiSkill: demo-state
resets, references, direction tags), then the penalty shaping (off-policy algorithms), which
reads those tags.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from bidirpen_ray.envs.penalty_wrapper import PENALTY_KEY, PenaltyRewardWrapper
from bidirpen_ray.envs.registry import make_env


def make_training_env(env_config: Mapping[str, Any]) -> gym.Env[Any, Any]:
    """The env ``env_config["name"]`` with the curriculum and penalty wrappers it needs."""
    env = make_env(env_config["name"], **dict(env_config.get("env_kwargs") or {}))
    curriculum = env_config.get("curriculum")
    if curriculum:
        from bidirpen_ray.curriculum.reset_wrapper import CurriculumResetWrapper

        env = CurriculumResetWrapper(env, curriculum)
    penalty = env_config.get(PENALTY_KEY)
    if penalty:
        env = PenaltyRewardWrapper(env, penalty)
    return env
