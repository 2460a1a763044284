"""Learner connector: mark demonstration transitions in the train batch (RLPD, Ball et al. 2023).

RLPD's symmetric sampling fills each batch half from the online replay buffer, half from the
demonstrations (§VI.B). The demo episodes carry ``DEMO_INFO_KEY = True`` in every info; this
piece turns that into the ``IS_DEMO`` column, so the learner can measure the share of demo
transitions it actually trained on instead of trusting the sampler.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.utils.annotations import override

#: Info key set on every step of a demonstration episode.
DEMO_INFO_KEY = "is_demo"
#: Batch column: 1.0 for demonstration transitions, 0.0 for online ones, ``float32 [B]``.
IS_DEMO = "is_demo"


class AddDemoFlagToBatch(ConnectorV2):
    """Write ``IS_DEMO`` for every transition (read from the transition's start info)."""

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
            n = len(episode)
            flags = [
                float(bool(info.get(DEMO_INFO_KEY, False)))
                for info in episode.get_infos(slice(0, n))
            ]
            self.add_n_batch_items(
                batch,
                IS_DEMO,
                items_to_add=np.asarray(flags, dtype=np.float32),
                num_items=n,
                single_agent_episode=episode,
            )
        return batch
