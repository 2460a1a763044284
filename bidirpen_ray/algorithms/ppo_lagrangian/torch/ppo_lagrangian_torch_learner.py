"""PPO-Lagrangian (§VI.A safety baseline): max J_r subject to J_c ≤ d, Lagrangian relaxation.

The penalty P_total is a constraint cost here, not reward shaping: ``PenaltyRewardShaping`` runs in
cost mode (rewards untouched, p_t recorded), ``CostAdvantageEstimation`` adds cost advantages, and
the surrogate uses ``(A^r − λ_L A^c) / (1 + λ_L)`` (Ray et al. 2019, "Benchmarking Safe
Exploration"). After every update λ_L ← clip(λ_L + η (Ĵ_c − d), 0, λ_max), with Ĵ_c the mean
episode cost of the batch. With the penalty off there is no cost and this is plain PPO.
"""

from __future__ import annotations

from typing import Any

import torch
from ray.rllib.connectors.learner import GeneralAdvantageEstimation
from ray.rllib.core.columns import Columns
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import ModuleID

from bidirpen_ray import metrics
from bidirpen_ray.algorithms.bidir_ppo.losses import (
    cost_value_loss,
    lagrangian_advantages,
    updated_multiplier,
)
from bidirpen_ray.algorithms.bidir_ppo.torch.bidir_ppo_torch_learner import BidirPPOTorchLearner
from bidirpen_ray.algorithms.ppo_lagrangian.ppo_lagrangian import lagrangian_settings
from bidirpen_ray.connectors.cost_advantage_estimation import (
    COST_ADVANTAGES,
    COST_VALUE_TARGETS,
    CostAdvantageEstimation,
)


class PPOLagrangianTorchLearner(BidirPPOTorchLearner):
    """BidirPPO's learner with the penalty as a Lagrangian-constrained cost."""

    shape_rewards = False

    @override(BidirPPOTorchLearner)
    def build(self) -> None:
        super().build()
        self.lagrangian = lagrangian_settings(self.config)
        if self._learner_connector is not None and self.penalty is not None:
            self._learner_connector.insert_after(
                GeneralAdvantageEstimation,
                CostAdvantageEstimation(gamma=self.config.gamma, lambda_=self.config.lambda_),
            )

    def _multiplier(self, module_id: ModuleID) -> torch.Tensor:
        buffer: torch.Tensor = self.module[module_id].unwrapped().lagrange_multiplier
        return buffer

    @override(BidirPPOTorchLearner)
    def policy_advantages(self, module_id: ModuleID, batch: dict[str, Any]) -> torch.Tensor:
        reward_adv = super().policy_advantages(module_id, batch)
        if COST_ADVANTAGES not in batch:
            return reward_adv
        lam = self._multiplier(module_id).detach()
        return lagrangian_advantages(reward_adv, batch[COST_ADVANTAGES], lam)

    @override(BidirPPOTorchLearner)
    def extra_loss(
        self,
        module_id: ModuleID,
        module: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, Any],
        loss_mask: torch.Tensor | None,
        logged: dict[str, Any],
    ) -> torch.Tensor:
        if COST_VALUE_TARGETS not in batch:
            return torch.zeros((), device=self._device)
        cost_values = module.compute_cost_values(batch, fwd_out.get(Columns.EMBEDDINGS))
        cost_vf_loss = cost_value_loss(cost_values, batch[COST_VALUE_TARGETS], loss_mask)
        logged[metrics.COST_VF_LOSS] = cost_vf_loss
        logged[metrics.LAGRANGE_MULTIPLIER] = self._multiplier(module_id).detach().clone()
        vf_coeff = float(self.config.get_config_for_module(module_id).vf_loss_coeff)
        return vf_coeff * cost_vf_loss

    @override(BidirPPOTorchLearner)
    def after_gradient_based_update(self, *, timesteps: dict[str, Any]) -> None:
        super().after_gradient_based_update(timesteps=timesteps)
        if self.penalty is None:
            return
        key = (
            metrics.EPISODE_COST_MEAN
            if metrics.EPISODE_COST_MEAN in self.metrics
            else metrics.PENALTY_TOTAL
        )
        if key not in self.metrics:
            return
        episode_cost = float(self.metrics.peek(key))
        for module_id in self.module.keys():  # noqa: SIM118 -- MultiRLModule is not a dict
            lam = self._multiplier(module_id)
            lam.copy_(
                updated_multiplier(
                    lam,
                    episode_cost,
                    cost_limit=self.lagrangian.cost_limit,
                    multiplier_lr=self.lagrangian.multiplier_lr,
                    multiplier_max=self.lagrangian.multiplier_max,
                )
            )
            self.metrics.log_value((module_id, metrics.LAGRANGE_MULTIPLIER), float(lam), window=1)
