"""Bidirectional-penalty PPO (§VI.A): RLlib's PPO with our learner and dual-value RL module.

The four configurations of Table I come from two switches carried in ``learner_config_dict``:
the penalty (``penalty`` present → rewards shaped before GAE) and bidirectional learning
(reverse starts from the env, V_F/V_R heads combined as V_C = α V_F + (1 − α) V_R).
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.ppo import PPO, PPOConfig
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override

from bidirpen_ray.algorithms.bidir_ppo.torch.dual_value_ppo_torch_rl_module import (
    DualValuePPOTorchRLModule,
)


class BidirPPOConfig(PPOConfig):
    """``PPOConfig`` whose learner is :class:`BidirPPOTorchLearner`."""

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or BidirPPO)

    @override(PPOConfig)
    def get_default_learner_class(self) -> Any:
        from bidirpen_ray.algorithms.bidir_ppo.torch.bidir_ppo_torch_learner import (
            BidirPPOTorchLearner,
        )

        return BidirPPOTorchLearner

    @override(PPOConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        if self.learner_config_dict.get("bidirectional"):
            return RLModuleSpec(module_class=DualValuePPOTorchRLModule)
        return super().get_default_rl_module_spec()

    @override(PPOConfig)
    def validate(self) -> None:
        super().validate()
        settings = self.learner_config_dict
        alpha = settings.get("alpha", 0.5)
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"learner_config_dict['alpha'] = {alpha} must lie in [0, 1]")
        if settings.get("beta", 0.0) < 0:
            raise ValueError(f"learner_config_dict['beta'] = {settings['beta']} must be >= 0")


class BidirPPO(PPO):
    """PPO with bidirectional penalties; see :class:`BidirPPOConfig`."""

    @classmethod
    @override(PPO)
    def get_default_config(cls) -> BidirPPOConfig:
        return BidirPPOConfig()
