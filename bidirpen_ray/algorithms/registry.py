"""The algorithm registry: algorithm name -> the function building its RLlib config, nothing else.

Each entry is ``"module:function"`` and imported only when asked for, because each algorithm pulls
in its own RLlib parts (SAC's replay buffers, PPO's GAE connectors). What an algorithm *is* (its
settings, where its penalty is computed, its demos, the tasks it supports) is its entry in
:mod:`bidirpen_ray.config.catalogue`; the names here are the catalogue's, in its order
(``tests/unit`` checks both agree).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

    from bidirpen_ray.config.schema import ExperimentConfig

#: Algorithm name -> ``"module:function"`` building its RLlib config from the experiment
#: (training hyper-parameters and RL module).
ALGORITHM_BUILDERS: dict[str, str] = {
    "ppo": "bidirpen_ray.algorithms.bidir_ppo.builder:bidir_ppo_config",
    "sac": "bidirpen_ray.algorithms.bidir_sac.builder:bidir_sac_config",
    "rlpd": "bidirpen_ray.algorithms.bidir_rlpd.builder:bidir_rlpd_config",
    "ppo_lagrangian": "bidirpen_ray.algorithms.ppo_lagrangian.builder:ppo_lagrangian_config",
    "ppo_kl": "bidirpen_ray.algorithms.bidir_ppo.builder:bidir_ppo_config",
    "rllib_sac": "bidirpen_ray.algorithms.rllib_sac.builder:rllib_sac_config",
    "dp": "bidirpen_ray.algorithms.diffusion_policy.builder:diffusion_policy_config",
    "tdmpc2": "bidirpen_ray.algorithms.tdmpc2.builder:tdmpc2_config",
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
