"""RL module of TD-MPC2 (Hansen et al. 2024; §VI.D): the world model, and MPPI when acting.

* ``world_model``: :class:`~bidirpen_ray.algorithms.tdmpc2.world_model.WorldModel`, trained by
  the learner on replayed sub-trajectories (its losses need whole windows, not a per-row
  forward pass, so :meth:`_forward_train` returns nothing and the learner calls the model).
* Acting: :meth:`_forward_exploration` and :meth:`_forward_inference` plan with
  :class:`~bidirpen_ray.algorithms.tdmpc2.planner.MPPIPlanner` from the encoded observation
  (exploration adds the plan's σ-noise, inference does not). The module is stateful: its state
  per env is the last plan's mean ``[H, A]`` and whether the episode has taken a step. RLlib's
  EnvRunner starts every episode from :meth:`get_initial_state`, so planning is warm-started
  from the previous step within an episode and from zero at its start.
* Before the algorithm's ``seed_steps`` (Hansen et al.'s random exploration), the buffer
  ``planning`` is 0 and actions are uniform on the box; the algorithm sets it to 1 and the weight
  sync carries it to the EnvRunners.
* Planning happens in the [−1, 1] box; actions are mapped to the env's box on the way out.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.torch.torch_rl_module import TorchRLModule
from ray.rllib.utils.annotations import override

from bidirpen_ray.algorithms.tdmpc2.planner import MPPIConfig, MPPIPlanner
from bidirpen_ray.algorithms.tdmpc2.world_model import WorldModel, WorldModelSizes
from bidirpen_ray.config.schema import TDMPC2Settings
from bidirpen_ray.specs import settings_of

#: ``model_config`` keys (put there by :class:`~bidirpen_ray.algorithms.tdmpc2.tdmpc2.
#: TDMPC2Config`): ``algorithm.tdmpc2`` whole (a :class:`~bidirpen_ray.config.schema.
#: TDMPC2Settings`), the planner's discount γ (``algorithm.gamma``), the number of directions of
#: Q heads (2 when bidirectional) and α of ``Q_C = α Q_F + (1 − α) Q_R`` (1 with one direction).
TDMPC2_SETTINGS_KEY = "tdmpc2_settings"
DISCOUNT_KEY = "tdmpc2_discount"
DIRECTIONS_KEY = "tdmpc2_num_directions"
ALPHA_KEY = "tdmpc2_alpha"

#: The module's state.
PLAN_MEAN = "plan_mean"
STARTED = "started"


_OWNER = "the TD-MPC2 module"
_HINT = "TDMPC2Config puts it there; build the config with tdmpc2_config"


def model_config_value(model_config: Mapping[str, Any], key: str) -> Any:
    """``model_config[key]``; a clear error where TDMPC2Config did not put it there."""
    return settings_of(model_config, key, object, owner=_OWNER, hint=_HINT)


class TDMPC2TorchRLModule(TorchRLModule):
    """TD-MPC2's world model with MPPI acting (see the module docstring)."""

    @override(TorchRLModule)
    def setup(self) -> None:
        cfg = self.model_config
        settings = settings_of(cfg, TDMPC2_SETTINGS_KEY, TDMPC2Settings, owner=_OWNER, hint=_HINT)
        self.obs_dim = int(np.prod(self.observation_space.shape))
        self.action_dim = int(np.prod(self.action_space.shape))
        self.world_model = WorldModel(
            WorldModelSizes.of(
                settings,
                self.obs_dim,
                self.action_dim,
                num_directions=int(model_config_value(cfg, DIRECTIONS_KEY)),
            )
        )
        self.mppi = MPPIConfig.of(settings, discount=float(model_config_value(cfg, DISCOUNT_KEY)))
        self.planner = MPPIPlanner(self.mppi, self.action_dim)
        self.alpha = float(model_config_value(cfg, ALPHA_KEY))
        low = torch.as_tensor(self.action_space.low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(self.action_space.high, dtype=torch.float32).reshape(-1)
        self.register_buffer("action_low", low.clone())
        self.register_buffer("action_high", high.clone())
        self.register_buffer("planning", torch.zeros(()))

    # -- training -----------------------------------------------------------------------------
    @override(TorchRLModule)
    def _forward_train(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        """Nothing: the learner's loss rolls the world model over whole sub-trajectories."""
        return {}

    def to_env_actions(self, unit: torch.Tensor) -> torch.Tensor:
        """[−1, 1] → the env's action box."""
        return self.action_low + (unit + 1) * 0.5 * (self.action_high - self.action_low)

    def to_unit_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """The env's action box → [−1, 1] (what the world model is trained on)."""
        span = torch.clamp(self.action_high - self.action_low, min=1e-8)
        return torch.clamp(2 * (actions - self.action_low) / span - 1, -1, 1)

    # -- acting -------------------------------------------------------------------------------
    @override(TorchRLModule)
    def is_stateful(self) -> bool:
        return True

    @override(TorchRLModule)
    def get_initial_state(self) -> dict[str, torch.Tensor]:
        return {
            PLAN_MEAN: torch.zeros(self.mppi.horizon, self.action_dim),
            STARTED: torch.zeros(()),
        }

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: dict[str, torch.Tensor], explore: bool
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One step for a batch of envs: ``[B, D]`` obs and their state → env actions."""
        mean = state[PLAN_MEAN].to(obs.dtype)
        started = state[STARTED].reshape(-1, 1, 1).to(obs.dtype)
        if float(self.planning) < 0.5:  # the seed phase: uniform on the box
            unit = torch.rand(obs.shape[0], self.action_dim, device=obs.device) * 2 - 1
            new_mean = mean
        else:
            warm = mean * started  # an episode's first step plans from zero
            plan = self.planner.plan(
                self.world_model,
                self.world_model.encode(obs),
                warm_start=warm,
                explore=explore,
                alpha=self.alpha,
            )
            unit, new_mean = plan.action, plan.mean
        new_state = {PLAN_MEAN: new_mean, STARTED: torch.ones(obs.shape[0], device=obs.device)}
        return self.to_env_actions(unit), new_state

    def _act_on_batch(self, batch: dict[str, Any], explore: bool) -> dict[str, Any]:
        obs = batch[Columns.OBS]
        timed = obs.dim() == 3  # RLlib adds a time rank for stateful modules
        flat = obs[:, -1] if timed else obs
        action, state = self.act(flat.float(), batch[Columns.STATE_IN], explore)
        return {
            Columns.ACTIONS: action[:, None] if timed else action,
            Columns.STATE_OUT: state,
        }

    @override(TorchRLModule)
    def _forward_inference(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._act_on_batch(batch, explore=False)

    @override(TorchRLModule)
    def _forward_exploration(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._act_on_batch(batch, explore=True)

    @override(TorchRLModule)
    def _forward(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._act_on_batch(batch, explore=False)
