"""Diffusion Policy's RLlib config (§VI.C): built from ``algorithm.dp`` handed whole."""

from __future__ import annotations

import pytest

from bidirpen_ray.config import load_config


def test_the_builder_hands_the_dp_settings_whole() -> None:
    from bidirpen_ray.algorithms.diffusion_policy.builder import diffusion_policy_config
    from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module import (
        DP_SETTINGS_KEY,
    )
    from bidirpen_ray.algorithms.diffusion_policy.windows import Horizons

    exp = load_config(
        None,
        [
            "algorithm.name=dp",
            "env.name=PickCube-v1",
            "algorithm.dp.action_horizon=4",
            "algorithm.dp.batch_size=64",
            "algorithm.dp.lr=3e-4",
        ],
    )
    config = diffusion_policy_config(exp)
    assert config.dp_settings is exp.algorithm.dp
    assert config.horizons == Horizons(obs=2, action=4, prediction=16)
    assert config._model_config_auto_includes[DP_SETTINGS_KEY] is exp.algorithm.dp
    # RLlib's own fields carry the schema's
    assert config.lr == 3e-4
    assert config.train_batch_size_per_learner == 64
    assert config.control_mode == exp.env.control_mode


def test_a_config_without_the_settings_is_refused_with_what_to_do() -> None:
    from bidirpen_ray.algorithms.diffusion_policy.diffusion_policy import DiffusionPolicyConfig

    with pytest.raises(ValueError, match="diffusion_policy_config"):
        DiffusionPolicyConfig().dp  # noqa: B018
