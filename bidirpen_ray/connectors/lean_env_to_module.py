"""The env-to-module half of the lean sampling path (§V sampling).

RLlib's default env-to-module pipeline runs five pieces per step (observations from episodes,
time rank, states, batching, numpy-to-tensor), each timed into the EnvRunner's metrics and each
walking the episodes. For a **stateless, single-agent** RLModule four of them do nothing but
bookkeeping: the module needs only the newest observation of every ongoing episode, batched
and on its device. This piece does exactly that in one pass, with RLlib's own ``batch`` and
``convert_to_torch_tensor`` so the tensor is the one the default pipeline builds (the
equivalence test compares whole sampled episodes of both paths).

Stateful modules (TD-MPC2's warm-started plan, Diffusion Policy's action chunk) keep RLlib's
default pipeline: they need the ``STATE_IN`` and time-rank pieces this one leaves out.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.rl_module import RLModule
from ray.rllib.utils.spaces.space_utils import batch as batch_items
from ray.rllib.utils.torch_utils import convert_to_torch_tensor


class LatestObservationsToTensor(ConnectorV2):
    """Stack the newest observation of each episode into the module's ``obs`` tensor.

    Args:
        input_observation_space: The env's single observation space.
        input_action_space: The env's single action space.
        device: The module's torch device (the EnvRunner's, usually CPU).
    """

    def __init__(
        self,
        input_observation_space: gym.Space | None = None,
        input_action_space: gym.Space | None = None,
        *,
        device: Any = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self._device = device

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
        if Columns.OBS in batch:
            return batch
        if rl_module.is_stateful():
            raise ValueError(
                f"{type(rl_module).__name__} is stateful; the lean sampling path serves "
                "stateless modules only (set algorithm.sampling_connectors: rllib)"
            )
        observations = batch_items([episode.get_observations(-1) for episode in episodes])
        batch[Columns.OBS] = convert_to_torch_tensor(observations, device=self._device)
        return batch
