"""Learner connector: add each timestep's episode direction as a batch column (§III.C).

The dual-value learner trains V_F on forward and V_R on reverse episodes, so every row of the train
batch -- including the bootstrap step PPO appends to each episode -- needs its episode's
direction. Placed before ``BatchIndividualItems`` (after the bootstrap step was appended), where
columns are still per-episode lists that the batching piece turns into aligned rows.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.utils.annotations import override

from bidirpen_ray.envs import info_keys

#: Batch column: 1.0 for rows of reverse episodes, 0.0 for forward ones.
IS_REVERSE = "is_reverse"


class AddDirectionToBatch(ConnectorV2):
    """Write ``IS_REVERSE`` for every timestep of every episode into the train batch."""

    @override(ConnectorV2)
    def __call__(
        self,
        *,
        rl_module: Any,
        batch: dict[str, Any],
        episodes: list[Any],
        explore: bool | None = None,
        shared_data: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> Any:
        for episode in self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False):
            flag = float(bool(episode.get_infos(0).get(info_keys.IS_REVERSE, False)))
            self.add_n_batch_items(
                batch,
                IS_REVERSE,
                items_to_add=np.full(len(episode), flag, dtype=np.float32),
                num_items=len(episode),
                single_agent_episode=episode,
            )
        return batch
