"""PPO-Lagrangian (§VI.A): config and algorithm; see the learner for the method."""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override

from bidirpen_ray.algorithms.bidir_ppo.bidir_ppo import BidirPPO, BidirPPOConfig
from bidirpen_ray.algorithms.ppo_lagrangian.torch.ppo_lagrangian_torch_rl_module import (
    PPOLagrangianTorchRLModule,
    lagrangian_module_settings,
)
from bidirpen_ray.config.schema import LagrangianConfig


class PPOLagrangianConfig(BidirPPOConfig):
    """BidirPPO's config with the Lagrangian learner and the cost-critic module.

    Attributes:
        lagrangian_settings: The experiment's ``algorithm.lagrangian`` section, whole (the
            learner's d, η, λ_max); set by the builder, ``None`` until then.
    """

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or PPOLagrangian)
        self.lagrangian_settings: LagrangianConfig | None = None

    @override(BidirPPOConfig)
    def get_default_learner_class(self) -> Any:
        from bidirpen_ray.algorithms.ppo_lagrangian.torch.ppo_lagrangian_torch_learner import (
            PPOLagrangianTorchLearner,
        )

        return PPOLagrangianTorchLearner

    @override(BidirPPOConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        return RLModuleSpec(module_class=PPOLagrangianTorchRLModule)

    @override(BidirPPOConfig)
    def validate(self) -> None:
        """BidirPPO's checks, and the ``algorithm.lagrangian`` section for the learner and the
        module (its ranges were checked by the schema)."""
        super().validate()
        lagrangian_settings(self)
        lagrangian_module_settings(self.model_config)


def lagrangian_settings(config: AlgorithmConfig) -> LagrangianConfig:
    """The ``algorithm.lagrangian`` section a :class:`PPOLagrangianConfig` carries.

    Raises:
        ValueError: ``config`` carries none (it was not built by this package's builders).
    """
    settings = getattr(config, "lagrangian_settings", None)
    if not isinstance(settings, LagrangianConfig):
        raise ValueError(
            "PPOLagrangianConfig.lagrangian_settings must be the experiment's algorithm.lagrangian "
            f"section (LagrangianConfig), got {type(settings).__name__}; build the config with "
            "bidirpen_ray.runtime.bridge.build_algorithm_config"
        )
    return settings


class PPOLagrangian(BidirPPO):
    """PPO with the penalty cost as a Lagrangian constraint."""

    @classmethod
    @override(BidirPPO)
    def get_default_config(cls) -> PPOLagrangianConfig:
        return PPOLagrangianConfig()
