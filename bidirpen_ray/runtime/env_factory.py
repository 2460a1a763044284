"""Build the env of a trial from its ``env_config`` (the RLlib env creator).

``env_config`` is the dict made by :func:`bidirpen_ray.runtime.bridge.env_config_for`:
``{"name": str, "env_kwargs": dict, "penalty": PenaltySpec | None, "curriculum": CurriculumSpec |
None}`` (:mod:`bidirpen_ray.specs`: frozen, pickled by value), so remote EnvRunners rebuild the
same env. Wrapping order: the task, then the curriculum's reset wrapper (ManiSkill: demo-state
resets, references, direction tags), then the penalty shaping (off-policy algorithms), which
reads those tags.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym

from bidirpen_ray.envs.penalty_wrapper import PENALTY_KEY, PenaltyRewardWrapper
from bidirpen_ray.envs.registry import get_entry, make_env

#: ``env_config`` key: RLlib builds the EnvRunner's envs as one batched ManiSkill simulator
#: (``env.vectorize: batched``), calling :func:`make_training_env` with :data:`NUM_ENVS_KEY`.
BATCHED_KEY = "batched"
#: What RLlib's vector entry point adds to ``env_config``: the sub-envs to build.
NUM_ENVS_KEY = "num_envs"


def make_training_env(env_config: Mapping[str, Any]) -> Any:
    """The env ``env_config["name"]`` with the curriculum and penalty wrappers it needs; through
    RLlib's vector entry point (``num_envs`` set, ``batched`` on) the
    :class:`~bidirpen_ray.runtime.batched_env.BatchedManiSkillEnv` of that many sub-envs."""
    if env_config.get(BATCHED_KEY) and env_config.get(NUM_ENVS_KEY) is not None:
        return make_training_vector_env(env_config, int(env_config[NUM_ENVS_KEY]))
    return make_single_training_env(env_config)


def make_training_vector_env(env_config: Mapping[str, Any], num_envs: int) -> Any:
    """One batched ManiSkill simulator of ``num_envs`` sub-envs, curriculum and penalty per
    sub-env (``env.vectorize: batched``)."""
    from bidirpen_ray.runtime.batched_env import make_batched_env

    entry = get_entry(env_config["name"])
    if entry.family != "maniskill":
        raise ValueError(
            f"env.vectorize: batched needs a ManiSkill task, got {env_config['name']!r}"
        )
    kwargs = {**entry.kwargs, **dict(env_config.get("env_kwargs") or {})}
    return make_batched_env(
        kwargs,
        num_envs,
        curriculum=env_config.get("curriculum"),
        penalty=env_config.get(PENALTY_KEY),
    )


def make_single_training_env(env_config: Mapping[str, Any]) -> gym.Env[Any, Any]:
    """One env of ``env_config`` (``env.vectorize: per_env``, and evaluation)."""
    env = make_env(env_config["name"], **dict(env_config.get("env_kwargs") or {}))
    curriculum = env_config.get("curriculum")
    if curriculum:
        from bidirpen_ray.curriculum.reset_wrapper import CurriculumResetWrapper

        env = CurriculumResetWrapper(env, curriculum)
    penalty = env_config.get(PENALTY_KEY)
    if penalty:
        env = PenaltyRewardWrapper(env, penalty)
    if env_config.get(CRASH_ONCE_KEY):
        env = CrashOnceWrapper(env, Path(env_config[CRASH_ONCE_KEY]))
    return env


#: ``env_config`` key for fault-injection tests (never set from a config file): a folder; the
#: first env, in any process, to take :data:`CRASH_AFTER_STEPS` steps claims ``crashed`` in it
#: and kills its process (an EnvRunner dying mid-sample, as RLlib's ``CartPoleCrashing`` does).
CRASH_ONCE_KEY = "crash_once_dir"
CRASH_AFTER_STEPS = 150


class CrashOnceWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """Kill this process once, mid-episode, the first time any env gets to step
    :data:`CRASH_AFTER_STEPS` (tests only; :data:`CRASH_ONCE_KEY`)."""

    def __init__(self, env: gym.Env[Any, Any], marker_dir: Path) -> None:
        super().__init__(env)
        self._marker = marker_dir / "crashed"
        self._steps = 0

    def step(self, action: Any) -> Any:
        self._steps += 1
        if self._steps == CRASH_AFTER_STEPS:
            try:
                self._marker.open("x").close()  # exactly one env in all processes claims it
            except FileExistsError:
                pass
            else:
                os._exit(1)
        return self.env.step(action)
