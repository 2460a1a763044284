"""Learner connector: GAE on the penalty *cost* stream, for PPO-Lagrangian (§VI.A baseline).

PPO-Lagrangian treats the per-step penalty p_t (recorded by ``PenaltyRewardShaping`` in cost mode)
as a constraint cost c_t instead of shaping the reward. This piece, appended after RLlib's own
GAE, computes cost value targets and cost advantages from the module's cost critic exactly as
GAE does for rewards (RLlib's ``compute_value_targets``), row-aligned with the padded batch.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core.columns import Columns
from ray.rllib.utils.annotations import override
from ray.rllib.utils.numpy import convert_to_numpy
from ray.rllib.utils.postprocessing.value_predictions import compute_value_targets

from bidirpen_ray.connectors.penalty_reward_shaping import STEP_PENALTIES

#: Batch columns written by this piece.
COST_ADVANTAGES = "cost_advantages"
COST_VALUE_TARGETS = "cost_value_targets"


class CostAdvantageEstimation(ConnectorV2):
    """Cost GAE (γ, λ as for rewards); needs a module with ``compute_cost_values(batch)``."""

    def __init__(
        self,
        input_observation_space: Any = None,
        input_action_space: Any = None,
        *,
        gamma: float,
        lambda_: float,
        **kwargs: Any,
    ) -> None:
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self.gamma = gamma
        self.lambda_ = lambda_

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
        sa_episodes = list(
            self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False)
        )
        for module_id, module_batch in batch.items():
            module = rl_module[module_id]
            if not hasattr(module, "compute_cost_values"):
                continue
            own = [ep for ep in sa_episodes if ep.module_id in (None, module_id)]
            # After PPO's padding each episode has one bootstrap step more than it has costs.
            costs = np.concatenate(
                [
                    np.append(
                        np.asarray(ep.custom_data.get(STEP_PENALTIES, np.zeros(len(ep) - 1))), 0.0
                    )
                    for ep in own
                ]
            )
            with torch.no_grad():
                values_t = module.compute_cost_values(module_batch)
            values = convert_to_numpy(values_t)
            targets = compute_value_targets(
                values=values,
                rewards=costs,
                terminateds=convert_to_numpy(module_batch[Columns.TERMINATEDS]),
                truncateds=convert_to_numpy(module_batch[Columns.TRUNCATEDS]),
                gamma=self.gamma,
                lambda_=self.lambda_,
            )
            advantages = targets - values
            advantages = (advantages - advantages.mean()) / max(1e-4, float(advantages.std()))
            device = values_t.device
            module_batch[COST_ADVANTAGES] = torch.as_tensor(
                advantages, dtype=torch.float32, device=device
            )
            module_batch[COST_VALUE_TARGETS] = torch.as_tensor(
                targets, dtype=torch.float32, device=device
            )
        return batch
