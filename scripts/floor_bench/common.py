"""What every learner of the floor benchmark shares: its shipped config, spaces, RLlib learner.

* :func:`experiment`: ``tune_configs/pushcube_<learner>.yaml`` through the package's loader
  (``bidirpen_ray.config.load_config``), with ``--set`` overrides;
* :func:`spaces`: the env's observation and action spaces, read from the env the config names
  (built once through the package's env registry) unless ``--obs-dim``/``--act-dim`` are given;
* :func:`learner_group`: the RLlib learner group of the training config
  (``bidirpen_ray.runtime.bridge.build_algorithm_config``), one local learner, no env;
* :class:`Section`: the cases of one row group (an update, or an inference call) that alternate
  with their GEMM floor.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from sac_bench.timing import Case

logger = logging.getLogger("floor_bench")

ROOT = Path(__file__).resolve().parents[2]
#: The shipped ManiSkill PushCube-v1 config of each learner.
CONFIGS = {
    "rlpd": ROOT / "tune_configs" / "pushcube_rlpd.yaml",
    "tdmpc2": ROOT / "tune_configs" / "pushcube_tdmpc2.yaml",
    "dp": ROOT / "tune_configs" / "pushcube_dp.yaml",
}
#: PushCube-v1's state observation and ``pd_ee_delta_pos`` action sizes: the fallback when the
#: env cannot be built (no ManiSkill or Vulkan here).
FALLBACK_DIMS = (35, 4)


@dataclasses.dataclass
class Section:
    """One row group: ``plain`` (b) and ``ours`` (c) time the same work, ``floor`` is filled in
    from the GEMMs of one ``plain`` call; ``ours_probe`` (default: ``ours``) is profiled once to
    compare its GEMM FLOPs with the plain path's; ``close`` runs when the section is done."""

    name: str
    plain: Case
    ours: Case
    ours_probe: Case | None = None
    info: dict[str, Any] = dataclasses.field(default_factory=dict)
    close: Callable[[], None] | None = None


def experiment(learner: str, overrides: list[str]) -> Any:
    """The shipped config of ``learner`` with ``overrides`` (``KEY=VALUE``) applied."""
    from bidirpen_ray.config import load_config

    return load_config(CONFIGS[learner], ["tracking.enabled=false", *overrides])


_SPACES: dict[tuple[Any, ...], tuple[gym.spaces.Box, gym.spaces.Box]] = {}


def box(n: int, bound: float) -> gym.spaces.Box:
    return gym.spaces.Box(-bound, bound, (n,), np.float32)


def spaces(exp: Any, obs_dim: int | None, act_dim: int | None) -> tuple[Any, Any]:
    """Observation and action spaces of ``exp``'s env (cached per task and controller)."""
    if obs_dim is not None and act_dim is not None:
        return box(obs_dim, np.inf), box(act_dim, 1.0)
    key = (exp.env.name, exp.env.control_mode, obs_dim, act_dim)
    if key not in _SPACES:
        try:
            from bidirpen_ray.envs.registry import make_env
            from bidirpen_ray.runtime.bridge import env_config_for

            env = make_env(exp.env.name, **env_config_for(exp)["env_kwargs"])
            obs_space, act_space = env.observation_space, env.action_space
            env.close()
        except Exception as err:  # no ManiSkill, no Vulkan: PushCube's known sizes
            logger.warning(
                "could not build %s (%s); using obs/act %s", exp.env.name, err, FALLBACK_DIMS
            )
            obs_space, act_space = box(FALLBACK_DIMS[0], np.inf), box(FALLBACK_DIMS[1], 1.0)
        if obs_dim is not None:
            obs_space = box(obs_dim, np.inf)
        if act_dim is not None:
            act_space = box(act_dim, 1.0)
        _SPACES[key] = (obs_space, act_space)
    return _SPACES[key]


def learner_group(exp: Any, obs_space: Any, act_space: Any) -> tuple[Any, Any, Any]:
    """(algorithm config, learner group, its local learner) of the training config on these
    spaces, one local learner; torch's thread count is restored afterwards."""
    from bidirpen_ray.runtime.bridge import build_algorithm_config

    threads = torch.get_num_threads()
    config = build_algorithm_config(exp)
    config.environment(observation_space=obs_space, action_space=act_space)
    config.learners(num_learners=0)
    group = config.build_learner_group()
    torch.set_num_threads(threads)
    return config, group, group._learner
