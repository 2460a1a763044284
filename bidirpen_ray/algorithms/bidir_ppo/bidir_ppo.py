"""Bidirectional-penalty PPO (§VI.A): RLlib's PPO with our learner and dual-value RL module.

The four configurations of Table I come from two switches of the run's
:class:`~bidirpen_ray.specs.LearnerSpec` (``learner_config_dict``; see
:mod:`bidirpen_ray.config.specs`): the penalty (``penalty`` set → rewards shaped before GAE)
and bidirectional learning (reverse starts from the env, V_F/V_R heads combined as
V_C = α V_F + (1 − α) V_R).
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.ppo import PPO, PPOConfig
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override

from bidirpen_ray.algorithms.bidir_ppo.torch.dual_value_ppo_torch_rl_module import (
    DualValuePPOTorchRLModule,
    dual_value_settings,
)
from bidirpen_ray.config.specs import learner_spec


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
        if learner_spec(self.learner_config_dict).bidirectional:
            return RLModuleSpec(module_class=DualValuePPOTorchRLModule)
        return super().get_default_rl_module_spec()

    @override(PPOConfig)
    def validate(self) -> None:
        """PPO's checks, a :class:`~bidirpen_ray.specs.LearnerSpec` to build the learner from and
        the dual-value module's settings (their values were range-checked by the schema)."""
        super().validate()
        learner_spec(self.learner_config_dict)
        dual_value_settings(self.model_config)


class BidirPPO(PPO):
    """PPO with bidirectional penalties; see :class:`BidirPPOConfig`."""

    @classmethod
    @override(PPO)
    def get_default_config(cls) -> BidirPPOConfig:
        return BidirPPOConfig()
