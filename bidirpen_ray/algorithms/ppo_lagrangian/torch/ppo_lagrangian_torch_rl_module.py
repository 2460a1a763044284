"""RL module of PPO-Lagrangian: the dual-value PPO module plus a cost critic and the multiplier.

The Lagrange multiplier λ_L is a registered *buffer*, not a parameter: no optimizer touches it,
but it is saved in every checkpoint and synced to the EnvRunners with the weights.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from ray.rllib.utils.annotations import override

from bidirpen_ray.algorithms.bidir_ppo.torch.dual_value_ppo_torch_rl_module import (
    DualValuePPOTorchRLModule,
)
from bidirpen_ray.config.schema import LagrangianConfig
from bidirpen_ray.specs import settings_of

#: ``model_config`` key of the experiment's ``algorithm.lagrangian`` section (λ_L's start).
LAGRANGIAN_SETTINGS_KEY = "bidirpen_lagrangian"


def lagrangian_module_settings(model_config: Mapping[str, Any]) -> LagrangianConfig:
    """The ``algorithm.lagrangian`` section in a module's ``model_config``.

    Raises:
        SettingsError: There is none (the config was not built by this package's builders).
    """
    return settings_of(
        model_config,
        LAGRANGIAN_SETTINGS_KEY,
        LagrangianConfig,
        owner="the PPO-Lagrangian module",
        hint="it is the experiment's algorithm.lagrangian section; build the config with "
        "bidirpen_ray.runtime.bridge.build_algorithm_config",
    )


class PPOLagrangianTorchRLModule(DualValuePPOTorchRLModule):
    """Actor, V_F / V_R reward critics, a cost critic V^c, and λ_L."""

    @override(DualValuePPOTorchRLModule)
    def setup(self) -> None:
        super().setup()
        self.cost_vf = self.catalog.build_vf_head(framework=self.framework)
        initial = lagrangian_module_settings(self.model_config).initial_multiplier
        self.register_buffer("lagrange_multiplier", torch.tensor(float(initial)))

    @override(DualValuePPOTorchRLModule)
    def get_non_inference_attributes(self) -> list[str]:
        return [*super().get_non_inference_attributes(), "cost_vf"]

    def compute_cost_values(
        self, batch: dict[str, Any], embeddings: torch.Tensor | None = None
    ) -> torch.Tensor:
        """V^c(s): expected discounted penalty cost from s."""
        if embeddings is None:
            embeddings = self.critic_embeddings(batch)
        out: torch.Tensor = self.cost_vf(embeddings).squeeze(-1)
        return out
