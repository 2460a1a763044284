"""Typed experiment configuration: schema, YAML loading, and the bridge to RLlib."""

from bidirpen_ray.config.loader import ConfigError, config_to_yaml, load_config
from bidirpen_ray.config.schema import ALGORITHM_NAMES, VARIANTS, ExperimentConfig

__all__ = [
    "ALGORITHM_NAMES",
    "VARIANTS",
    "ConfigError",
    "ExperimentConfig",
    "config_to_yaml",
    "load_config",
]
