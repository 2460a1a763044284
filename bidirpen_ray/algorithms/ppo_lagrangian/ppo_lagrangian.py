"""PPO-Lagrangian (§VI.A): config and algorithm; see the learner for the method."""

from __future__ import annotations

from typing import Any

from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override

from bidirpen_ray.algorithms.bidir_ppo.bidir_ppo import BidirPPO, BidirPPOConfig
from bidirpen_ray.algorithms.ppo_lagrangian.torch.ppo_lagrangian_torch_rl_module import (
    PPOLagrangianTorchRLModule,
)


class PPOLagrangianConfig(BidirPPOConfig):
    """BidirPPO's config with the Lagrangian learner and the cost-critic module."""

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or PPOLagrangian)

    @override(BidirPPOConfig)
    def get_default_learner_class(self) -> Any:
        from bidirpen_ray.algorithms.ppo_lagrangian.torch.ppo_lagrangian_torch_learner import (
            PPOLagrangianTorchLearner,
        )

        return PPOLagrangianTorchLearner

    @override(BidirPPOConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        return RLModuleSpec(module_class=PPOLagrangianTorchRLModule)


class PPOLagrangian(BidirPPO):
    """PPO with the penalty cost as a Lagrangian constraint."""

    @classmethod
    @override(BidirPPO)
    def get_default_config(cls) -> PPOLagrangianConfig:
        return PPOLagrangianConfig()
