"""TD-MPC2's RL module (§VI.D): acting by MPPI in the env's box, warm start, episode reset."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from bidirpen_ray.algorithms.tdmpc2.torch.tdmpc2_torch_rl_module import (
    ALPHA_KEY,
    DIRECTIONS_KEY,
    DISCOUNT_KEY,
    PLAN_MEAN,
    STARTED,
    TDMPC2_SETTINGS_KEY,
    TDMPC2TorchRLModule,
)
from bidirpen_ray.config.schema import TDMPC2Settings

OBS_DIM = 5
ACTION_BOX = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 0.5], np.float32))


#: A small model and planner (the schema's defaults elsewhere).
SMALL = TDMPC2Settings(
    latent_dim=16,
    enc_dim=16,
    mlp_dim=16,
    num_samples=16,
    num_elites=4,
    num_pi_trajs=2,
    iterations=2,
)


def _model_config(**overrides: object) -> dict[str, object]:
    return {
        TDMPC2_SETTINGS_KEY: SMALL,
        DISCOUNT_KEY: 0.99,
        DIRECTIONS_KEY: 1,
        ALPHA_KEY: 1.0,
        **overrides,
    }


def _module(**overrides: object) -> TDMPC2TorchRLModule:
    torch.manual_seed(0)
    return TDMPC2TorchRLModule(
        observation_space=gym.spaces.Box(-10, 10, (OBS_DIM,), np.float32),
        action_space=ACTION_BOX,
        model_config=_model_config(**overrides),
    )


def _state(module: TDMPC2TorchRLModule, n: int) -> dict[str, torch.Tensor]:
    return {k: v[None].expand(n, *v.shape).clone() for k, v in module.get_initial_state().items()}


def test_actions_lie_in_the_env_box_in_the_seed_phase_and_when_planning() -> None:
    module = _module()
    obs = torch.randn(64, OBS_DIM)
    for planning in (0.0, 1.0):
        module.planning.fill_(planning)
        for explore in (True, False):
            actions, state = module.act(obs, _state(module, 64), explore)
            low, high = torch.as_tensor(ACTION_BOX.low), torch.as_tensor(ACTION_BOX.high)
            assert bool(((actions >= low) & (actions <= high)).all())
            assert state[PLAN_MEAN].shape == (64, module.mppi.horizon, 2)
            assert bool((state[STARTED] == 1).all())


def test_an_episode_start_plans_from_zero_whatever_the_last_plan_was() -> None:
    module = _module()
    module.planning.fill_(1.0)
    obs = torch.randn(3, OBS_DIM)
    fresh = _state(module, 3)
    stale = {PLAN_MEAN: torch.full_like(fresh[PLAN_MEAN], 0.9), STARTED: torch.zeros(3)}
    torch.manual_seed(1)
    a, _ = module.act(obs, fresh, explore=False)
    torch.manual_seed(1)
    b, _ = module.act(obs, stale, explore=False)
    assert torch.equal(a, b)  # STARTED = 0: the stale mean is ignored
    stale[STARTED] = torch.ones(3)
    torch.manual_seed(1)
    c, _ = module.act(obs, stale, explore=False)
    assert not torch.equal(a, c)  # within an episode the last plan warm-starts the next


def test_unit_box_round_trip() -> None:
    module = _module()
    unit = torch.rand(10, 2) * 2 - 1
    assert torch.allclose(module.to_unit_actions(module.to_env_actions(unit)), unit, atol=1e-6)


def test_the_module_is_built_from_the_settings_and_the_curriculum_it_is_handed() -> None:
    module = _module(**{DIRECTIONS_KEY: 2, ALPHA_KEY: 0.25, DISCOUNT_KEY: 0.9})
    assert module.world_model.sizes.latent_dim == SMALL.latent_dim
    assert module.world_model.sizes.num_directions == 2
    assert module.alpha == 0.25
    assert (module.mppi.num_samples, module.mppi.iterations) == (16, 2)
    assert module.mppi.discount == 0.9


@pytest.mark.parametrize("missing", [TDMPC2_SETTINGS_KEY, DISCOUNT_KEY, DIRECTIONS_KEY, ALPHA_KEY])
def test_a_module_without_its_settings_says_what_is_missing(missing: str) -> None:
    config = _model_config()
    del config[missing]
    with pytest.raises(ValueError, match=missing):
        TDMPC2TorchRLModule(
            observation_space=gym.spaces.Box(-10, 10, (OBS_DIM,), np.float32),
            action_space=ACTION_BOX,
            model_config=config,
        )
