"""RLlib ConnectorV2 pieces that add the paper's penalties (one class per file)."""

from bidirpen_ray.connectors.add_direction_to_batch import IS_REVERSE, AddDirectionToBatch
from bidirpen_ray.connectors.penalty_reward_shaping import (
    RAW_REWARDS,
    STEP_PENALTIES,
    PenaltyRewardShaping,
    episode_penalties,
)

__all__ = [
    "IS_REVERSE",
    "RAW_REWARDS",
    "STEP_PENALTIES",
    "AddDirectionToBatch",
    "PenaltyRewardShaping",
    "episode_penalties",
]
