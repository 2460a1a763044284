"""Learner of RLPD (Ball et al. 2023 "Efficient Online RL with Offline Data"; §VI.B).

One ``update()`` call is one critic step; :class:`~bidirpen_ray.algorithms.bidir_rlpd.BidirRLPD`
makes ``utd_ratio`` of them per training step and flags only the last one for the actor
(``UPDATE_ACTOR_KEY`` in ``timesteps``), as RLPD's reference implementation does. Per call:

1. Critic (every call), discrete SAC with a REDQ-style target: a random subset 𝒵 of
   ``critic_subset_size`` target members,
   ``y = r' + γ^n (1 − d) Σ_a' π(a'|s') (min_{i∈𝒵} Q'_i(s', a') − α log π(a'|s'))``,
   and every member regresses on y with the mean squared error. r' is the stored, penalty-shaped
   reward (demos were shaped by the same penalty, so both halves of the batch agree).
2. Actor and temperature (flagged calls only):
   ``J_π = E_s Σ_a π(a|s) (α log π(a|s) − mean_i Q_i(s, a)) + ρ · E_π[P_total]`` -- the ensemble
   mean, and §VI.E's policy penalty as in BidirSAC; α is tuned towards the target entropy.
3. Polyak update of every target member (``DQNLearner.after_gradient_based_update``).

The paper's distillation objective ``KL(π_teacher ‖ π_θ) − λ P_total`` (§VI.B) is read as RLPD's
RL objective on demonstration + online data: the demos play the teacher, entering through the
symmetric batches; P_total enters through r' and the policy term.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch
from ray.rllib.algorithms.sac.sac_learner import (
    ACTION_LOG_PROBS,
    ACTION_LOG_PROBS_NEXT,
    ACTION_PROBS,
    ACTION_PROBS_NEXT,
    LOGPS_KEY,
    QF_LOSS_KEY,
    QF_MAX_KEY,
    QF_MEAN_KEY,
    QF_MIN_KEY,
    TD_ERROR_MEAN_KEY,
)
from ray.rllib.connectors.learner import BatchIndividualItems
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.learner import POLICY_LOSS_KEY
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import ALL_MODULES
from ray.rllib.utils.typing import ModuleID, ParamDict, TensorType

from bidirpen_ray import metrics
from bidirpen_ray.algorithms.bidir_rlpd.torch.bidir_rlpd_torch_rl_module import (
    QF_ENSEMBLE_PREDS,
    QF_ENSEMBLE_TARGET_NEXT,
)
from bidirpen_ray.algorithms.bidir_sac.torch.bidir_sac_torch_learner import BidirSACTorchLearner
from bidirpen_ray.connectors.add_info_column_to_batch import IS_DEMO, add_demo_flag_column

#: ``timesteps`` key of ``Learner.update``: whether this critic step also updates the actor.
UPDATE_ACTOR_KEY = "rlpd_update_actor"
ALPHA_LOSS_KEY = "alpha_loss"


class BidirRLPDTorchLearner(BidirSACTorchLearner):
    """RLPD's ensemble critic and UTD schedule on top of the BidirSAC learner's penalty parts."""

    @override(BidirSACTorchLearner)
    def build(self) -> None:
        super().build()
        self._update_actor = True
        if self._learner_connector is not None:
            self._learner_connector.insert_before(BatchIndividualItems, add_demo_flag_column())

    @override(BidirSACTorchLearner)
    def configure_optimizers_for_module(self, module_id: ModuleID, config: Any = None) -> None:
        module = self._module[module_id]
        # One Adam over all members: each member's loss term touches only its own parameters,
        # so this equals one optimizer per member (Adam is per-parameter).
        params_critic = self.get_parameters(module.qf_ensemble)
        self.register_optimizer(
            module_id=module_id,
            optimizer_name="qf",
            optimizer=torch.optim.Adam(params_critic, eps=1e-7),
            params=params_critic,
            lr_or_lr_schedule=config.critic_lr,
        )
        params_actor = self.get_parameters(module.pi_encoder) + self.get_parameters(module.pi)
        self.register_optimizer(
            module_id=module_id,
            optimizer_name="policy",
            optimizer=torch.optim.Adam(params_actor, eps=1e-7),
            params=params_actor,
            lr_or_lr_schedule=config.actor_lr,
        )
        temperature = self.curr_log_alpha[module_id]
        self.register_optimizer(
            module_id=module_id,
            optimizer_name="alpha",
            optimizer=torch.optim.Adam([temperature], eps=1e-7),
            params=[temperature],
            lr_or_lr_schedule=config.alpha_lr,
        )

    @override(BidirSACTorchLearner)
    def before_gradient_based_update(self, *, timesteps: dict[str, Any]) -> None:
        super().before_gradient_based_update(timesteps=timesteps)
        self._update_actor = bool(timesteps.get(UPDATE_ACTOR_KEY, True))

    def rlpd_loss(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        """Critic loss, plus actor and α losses on flagged steps (module docstring)."""
        if not isinstance(self._module[module_id].action_space, gym.spaces.Discrete):
            raise ValueError("BidirRLPD supports Discrete action spaces only")
        alpha = torch.exp(self.curr_log_alpha[module_id])
        log = self.metrics.log_dict

        # 1. Critic: REDQ target from a random subset of the target ensemble.
        q_all = fwd_out[QF_ENSEMBLE_PREDS]  # [E, B, A]
        target_all = fwd_out[QF_ENSEMBLE_TARGET_NEXT]  # [E, B, A]
        subset = torch.randperm(target_all.shape[0], device=target_all.device)[
            : config.critic_subset_size
        ]
        next_q = target_all[subset].min(dim=0).values
        probs_next, log_probs_next = fwd_out[ACTION_PROBS_NEXT], fwd_out[ACTION_LOG_PROBS_NEXT]
        next_v = (probs_next * (next_q - alpha.detach() * log_probs_next)).sum(-1)
        not_done = 1.0 - batch[Columns.TERMINATEDS].float()
        target = batch[Columns.REWARDS] + config.gamma ** batch["n_step"] * not_done * next_v
        target = target.detach()
        actions = batch[Columns.ACTIONS].to(dtype=torch.int64)
        index = actions.view(1, -1, 1).expand(q_all.shape[0], -1, 1)
        q_taken = q_all.gather(-1, index).squeeze(-1)  # [E, B]
        weights = batch["weights"].to(q_taken.dtype)
        critic_loss = (weights * (q_taken - target) ** 2).mean()
        self._temp_losses[(module_id, QF_LOSS_KEY)] = critic_loss
        log(
            {
                QF_LOSS_KEY: critic_loss,
                QF_MEAN_KEY: q_taken.mean(),
                QF_MAX_KEY: q_taken.max(),
                QF_MIN_KEY: q_taken.min(),
                TD_ERROR_MEAN_KEY: (q_taken.mean(0) - target).abs().mean(),
                metrics.RLPD_BATCH_DEMO_FRACTION: batch[IS_DEMO].float().mean(),
            },
            key=module_id,
            window=1,
        )
        self.metrics.log_value((module_id, metrics.RLPD_CRITIC_UPDATES), 1, reduce="lifetime_sum")
        total_loss = critic_loss
        if not self._update_actor:
            return total_loss

        # 2. Actor on the ensemble mean, plus §VI.E's policy penalty; then the temperature.
        probs, log_probs = fwd_out[ACTION_PROBS], fwd_out[ACTION_LOG_PROBS]
        q_mean = q_all.mean(0).detach()
        policy_loss = (probs * (alpha.detach() * log_probs - q_mean)).sum(-1).mean()
        term = self.policy_penalty_term(batch, probs)
        if term is not None:
            policy_loss = policy_loss + term
            log({metrics.SAC_POLICY_PENALTY: term}, key=module_id, window=1)
        neg_entropy = (probs * log_probs).sum(-1)
        alpha_loss = -torch.mean(
            self.curr_log_alpha[module_id] * (neg_entropy.detach() + self.target_entropy[module_id])
        )
        self._temp_losses[(module_id, POLICY_LOSS_KEY)] = policy_loss
        self._temp_losses[(module_id, ALPHA_LOSS_KEY)] = alpha_loss
        log(
            {
                POLICY_LOSS_KEY: policy_loss,
                ALPHA_LOSS_KEY: alpha_loss,
                "alpha_value": alpha[0],
                "target_entropy": self.target_entropy[module_id],
                LOGPS_KEY: log_probs.mean(),
            },
            key=module_id,
            window=1,
        )
        self.metrics.log_value((module_id, metrics.RLPD_ACTOR_UPDATES), 1, reduce="lifetime_sum")
        return total_loss + policy_loss + alpha_loss

    @override(BidirSACTorchLearner)
    def compute_loss_for_module(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        loss = self.rlpd_loss(module_id=module_id, config=config, batch=batch, fwd_out=fwd_out)
        self._log_direction_metrics(module_id, batch, fwd_out)
        return loss

    @override(BidirSACTorchLearner)
    def compute_gradients(
        self, loss_per_module: dict[ModuleID, TensorType], **kwargs: Any
    ) -> ParamDict:
        """Each optimizer's gradients from its own loss; optimizers without one this step
        (actor and α on critic-only steps) get no gradient, so Adam leaves them untouched."""
        grads: ParamDict = {}
        for module_id in set(loss_per_module) - {ALL_MODULES}:
            for optim_name, optim in self.get_optimizers_for_module(module_id):
                optim.zero_grad(set_to_none=True)
                loss = self._temp_losses.pop((module_id, f"{optim_name}_loss"), None)
                if loss is None:
                    continue
                loss.backward(retain_graph=True)
                grads.update(
                    {
                        pid: p.grad
                        for pid, p in self.filter_param_dict_for_optimizer(
                            self._params, optim
                        ).items()
                        if p.grad is not None
                    }
                )
        self._temp_losses.clear()
        return grads
