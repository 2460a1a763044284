"""The module-to-env half of the lean sampling path (§V sampling).

RLlib's default single-agent module-to-env pipeline runs six pieces per step: sample actions
from the distribution inputs, tensors to numpy, unbatch into per-episode items (through the map
structure the env-to-module batching memorised), remove a time rank, unsquash or clip a deep
copy of the actions, and listify every column for the vector env. For a stateless,
single-agent module the result is the same as sampling once, converting once and unsquashing
the batched actions: RLlib's ``EnvRunner`` indexes every column by env index and batches the
actions for the vector env itself. This piece does that, with RLlib's own distribution
classes and ``unsquash_action`` / ``clip_action`` (elementwise, so batching does not change a
single float).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.rl_module import RLModule
from ray.rllib.utils.numpy import convert_to_numpy
from ray.rllib.utils.spaces.space_utils import (
    clip_action,
    get_base_struct_from_space,
    unsquash_action,
)


class SampleActionsForVectorEnv(ConnectorV2):
    """Sample the module's actions and make them ready for the vector env, in one pass.

    Args:
        input_observation_space: The env's single observation space.
        input_action_space: The env's single action space.
        normalize_actions: Unsquash actions from [-1, 1] to the space's bounds
            (``config.normalize_actions``).
        clip_actions: Clip actions to the space's bounds (``config.clip_actions``; used only
            when ``normalize_actions`` is off, as in RLlib).
    """

    def __init__(
        self,
        input_observation_space: gym.Space | None = None,
        input_action_space: gym.Space | None = None,
        *,
        normalize_actions: bool,
        clip_actions: bool,
        **kwargs: Any,
    ) -> None:
        self._action_space_struct: Any = None
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self.normalize_actions = normalize_actions
        self.clip_actions = clip_actions

    def recompute_output_action_space(
        self, input_observation_space: gym.Space, input_action_space: gym.Space
    ) -> gym.Space:
        # Called by the pipeline whenever the input spaces are set (RLlib's own pieces do
        # the same); the action space is needed to unsquash.
        self._action_space_struct = get_base_struct_from_space(input_action_space)
        return input_action_space

    def __call__(
        self,
        *,
        rl_module: RLModule,
        batch: dict[str, Any],
        episodes: list[Any],
        explore: bool | None = None,
        shared_data: dict | None = None,
        **kwargs: Any,
    ) -> Any:
        if Columns.ACTIONS not in batch and Columns.ACTION_DIST_INPUTS in batch:
            dist_class = (
                rl_module.get_exploration_action_dist_cls()
                if explore
                else rl_module.get_inference_action_dist_cls()
            )
            dist = dist_class.from_logits(batch[Columns.ACTION_DIST_INPUTS])
            if not explore:
                dist = dist.to_deterministic()
            actions = dist.sample()
            batch[Columns.ACTIONS] = actions
            if Columns.ACTION_LOGP not in batch:
                batch[Columns.ACTION_LOGP] = dist.logp(actions)
        batch = convert_to_numpy(batch)
        if self.normalize_actions:
            batch[Columns.ACTIONS_FOR_ENV] = unsquash_action(
                batch[Columns.ACTIONS], self._action_space_struct
            )
        elif self.clip_actions:
            batch[Columns.ACTIONS_FOR_ENV] = clip_action(
                batch[Columns.ACTIONS], self._action_space_struct
            )
        return batch
