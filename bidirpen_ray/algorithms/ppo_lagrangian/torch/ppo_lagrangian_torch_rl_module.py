"""RL module of PPO-Lagrangian: the dual-value PPO module plus a cost critic and the multiplier.

The Lagrange multiplier λ_L is a registered *buffer*, not a parameter: no optimizer touches it,
but it is saved in every checkpoint and synced to the EnvRunners with the weights.
"""

from __future__ import annotations

from typing import Any

import torch
from ray.rllib.utils.annotations import override

from bidirpen_ray.algorithms.bidir_ppo.torch.dual_value_ppo_torch_rl_module import (
    DualValuePPOTorchRLModule,
)

#: ``model_config`` key of λ_L's initial value.
INITIAL_MULTIPLIER_KEY = "bidirpen_initial_multiplier"


class PPOLagrangianTorchRLModule(DualValuePPOTorchRLModule):
    """Actor, V_F / V_R reward critics, a cost critic V^c, and λ_L."""

    @override(DualValuePPOTorchRLModule)
    def setup(self) -> None:
        super().setup()
        self.cost_vf = self.catalog.build_vf_head(framework=self.framework)
        initial = float(self.model_config.get(INITIAL_MULTIPLIER_KEY, 0.0))
        self.register_buffer("lagrange_multiplier", torch.tensor(initial))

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
