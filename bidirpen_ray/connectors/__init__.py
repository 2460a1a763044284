"""RLlib ConnectorV2 pieces that add the paper's penalties (one class per file)."""

from bidirpen_ray.connectors.add_info_column_to_batch import (
    IS_DEMO,
    IS_REVERSE,
    AddInfoColumnToBatch,
    add_demo_flag_column,
    add_direction_column,
)
from bidirpen_ray.connectors.add_transition_penalty_to_batch import (
    STEP_PENALTY,
    AddTransitionPenaltyToBatch,
)
from bidirpen_ray.connectors.cost_advantage_estimation import (
    COST_ADVANTAGES,
    COST_VALUE_TARGETS,
    CostAdvantageEstimation,
)
from bidirpen_ray.connectors.penalty_reward_shaping import (
    RAW_REWARDS,
    STEP_PENALTIES,
    PenaltyRewardShaping,
    episode_penalties,
)

__all__ = [
    "COST_ADVANTAGES",
    "COST_VALUE_TARGETS",
    "IS_DEMO",
    "IS_REVERSE",
    "RAW_REWARDS",
    "STEP_PENALTIES",
    "STEP_PENALTY",
    "AddInfoColumnToBatch",
    "AddTransitionPenaltyToBatch",
    "CostAdvantageEstimation",
    "PenaltyRewardShaping",
    "add_demo_flag_column",
    "add_direction_column",
    "episode_penalties",
]
