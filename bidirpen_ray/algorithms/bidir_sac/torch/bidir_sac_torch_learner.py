"""Learner of bidirectional-penalty SAC (§VI.E, Haarnoja et al. 2018): an adapter from RLlib's
batch and forward outputs to the pure losses of :mod:`~bidirpen_ray.algorithms.bidir_sac.losses`.

Per update, top to bottom:

1. (learner connector, inserted in :meth:`build`) ``AddTransitionPenaltyToBatch`` tags each
   replayed transition with its episode's direction and adds its stored per-step penalty p and
   the optimal-action mask A*_s (or reference action a*) of its start state, all from the infos
   the ``EpisodeReplayBuffer`` keeps, as finished columns after RLlib's batching.
2. The losses (docs/method.md §VI.E): the critic regresses on ``y_t = r'_t + γ^n E_{a'∼π}[Q_targ(s',
   a') − α log π(a'|s')]``, where r' = r − ρ·p was shaped on the EnvRunner (the "adjusted
   reward" of §VI.E); the actor minimises ``E_s Σ_a π(a|s) (α log π(a|s) − min(Q_1, Q_2)(s, a))``
   plus, with ``algorithm.sac.policy_penalty``, §VI.E's ``+ P_total``:
   ``ρ · E_s[ω_D · ω_unused · C_unused · Σ_a π(a|s) · 1(a ∉ A*_s)]`` (discrete; the exact
   off-box probability for continuous actions); the deviation share of P_total depends on the
   next state only and is constant w.r.t. π, so it adds nothing
   (:mod:`~bidirpen_ray.algorithms.bidir_sac.policy_penalty`). RLlib's metrics are logged as
   RLlib's own SAC learner logs them.
3. The gradient step with one finiteness check for all gradients and the target update by
   foreach Polyak averaging (:mod:`~bidirpen_ray.algorithms.optim_utils`), on RLlib's schedule.
"""

from __future__ import annotations

import logging
from typing import Any

import gymnasium as gym
import numpy as np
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
    QF_PREDS,
    QF_TARGET_NEXT,
    QF_TWIN_LOSS_KEY,
    QF_TWIN_PREDS,
    TD_ERROR_MEAN_KEY,
)
from ray.rllib.algorithms.sac.torch.sac_torch_learner import SACTorchLearner
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.learner import POLICY_LOSS_KEY
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.core.rl_module.apis import TargetNetworkAPI
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import (
    LAST_TARGET_UPDATE_TS,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    NUM_TARGET_UPDATES,
    TD_ERROR_KEY,
)
from ray.rllib.utils.typing import ModuleID, ParamDict, TensorType

from bidirpen_ray import metrics
from bidirpen_ray.algorithms.bidir_sac import losses
from bidirpen_ray.algorithms.bidir_sac.policy_penalty import policy_penalty_is_active
from bidirpen_ray.algorithms.local_learner import limit_local_torch_threads
from bidirpen_ray.algorithms.optim_utils import checked_gradients, polyak_weighted_sum_
from bidirpen_ray.config.specs import learner_spec
from bidirpen_ray.connectors.add_info_column_to_batch import IS_DEMO, IS_REVERSE
from bidirpen_ray.connectors.add_transition_penalty_to_batch import (
    OPTIMAL_ACTIONS,
    REFERENCE_ACTION,
    STEP_PENALTY,
    AddTransitionPenaltyToBatch,
)
from bidirpen_ray.specs import PenaltySpec

logger = logging.getLogger(__name__)

#: RLlib's SAC loss key of the temperature's optimizer (``alpha``).
ALPHA_LOSS_KEY = "alpha_loss"


def transitions_from_batch(batch: dict[str, Any], gamma: float) -> losses.Transitions:
    """RLlib's train batch as the losses' :class:`~bidirpen_ray.algorithms.bidir_sac.losses.
    Transitions` (γ^n from the batch's ``n_step`` column where there is one, else γ)."""
    return losses.Transitions(
        actions=batch[Columns.ACTIONS],
        rewards=batch[Columns.REWARDS],
        terminateds=batch[Columns.TERMINATEDS],
        discount=gamma ** batch.get("n_step", 1),
        weights=batch.get("weights"),
        is_reverse=batch.get(IS_REVERSE),
        optimal_actions=batch.get(OPTIMAL_ACTIONS),
        reference_action=batch.get(REFERENCE_ACTION),
        is_demo=batch.get(IS_DEMO),
    )


class BidirSACTorchLearner(SACTorchLearner):
    """SAC learner with the §VI.E policy penalty and per-direction diagnostics.

    Reads the penalty of the run's :class:`~bidirpen_ray.specs.LearnerSpec` (None: off) and
    ``config.sac.policy_penalty`` (:class:`~bidirpen_ray.algorithms.bidir_sac.BidirSACConfig`).
    """

    @override(SACTorchLearner)
    def build(self) -> None:
        super().build()
        limit_local_torch_threads(self.config)
        self.penalty: PenaltySpec | None = learner_spec(self.config.learner_config_dict).penalty
        self.policy_penalty_active = policy_penalty_is_active(
            self.penalty, self.config.sac.policy_penalty
        )
        action_space = self.module[DEFAULT_MODULE_ID].action_space
        discrete = isinstance(action_space, gym.spaces.Discrete)
        num_actions = int(action_space.n) if discrete and self.policy_penalty_active else None
        action_dim = (
            int(np.prod(action_space.shape))
            if not discrete and self.policy_penalty_active
            else None
        )
        # a* arrives in env units; the squashed Gaussian lives in [-1, 1] when RLlib normalises
        # actions (its default), else in the env's own bounds.
        self._action_box = (
            None
            if discrete
            else losses.SquashedActionBox.for_box(
                action_space.low,
                action_space.high,
                normalised=bool(getattr(self.config, "normalize_actions", True)),
            )
        )
        if self._learner_connector is not None:
            AddTransitionPenaltyToBatch(num_actions=num_actions, action_dim=action_dim).insert_into(
                self._learner_connector
            )
        logger.debug(
            "BidirSAC learner: penalty %s, policy term %s",
            "on" if self.penalty else "off",
            "on" if self.policy_penalty_active else "off",
        )

    @override(SACTorchLearner)
    def compute_loss_for_module(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        """SAC's losses (:mod:`~bidirpen_ray.algorithms.bidir_sac.losses`) with the §VI.E
        policy term; each optimizer's loss goes to ``_temp_losses``, the sum is returned."""
        module = self._module[module_id]
        transitions = transitions_from_batch(batch, config.gamma)
        log_alpha = self.curr_log_alpha[module_id]
        target_entropy = self.target_entropy[module_id]
        heads = [fwd_out[QF_PREDS], *([fwd_out[QF_TWIN_PREDS]] if config.twin_q else [])]
        if isinstance(module.action_space, gym.spaces.Discrete):
            policy = losses.DiscretePolicy(
                fwd_out[ACTION_PROBS],
                fwd_out[ACTION_LOG_PROBS],
                fwd_out[ACTION_PROBS_NEXT],
                fwd_out[ACTION_LOG_PROBS_NEXT],
            )
            parts = losses.discrete_sac_losses(
                heads, fwd_out[QF_TARGET_NEXT], policy, transitions, log_alpha, target_entropy
            )
            term = self.discrete_policy_term(policy.probs, transitions)
            log_prob, q_logged = fwd_out[ACTION_LOG_PROBS], fwd_out[QF_PREDS]
        elif isinstance(module.action_space, gym.spaces.Box):
            sample = losses.ContinuousPolicySample(
                fwd_out["logp_resampled"], fwd_out["q_curr"], fwd_out["logp_next_resampled"]
            )
            parts = losses.continuous_sac_losses(
                heads, fwd_out["q_target_next"], sample, transitions, log_alpha, target_entropy
            )
            term = self.continuous_policy_term(fwd_out[Columns.ACTION_DIST_INPUTS], transitions)
            log_prob, q_logged = sample.log_prob, sample.q
        else:
            raise ValueError(
                f"Unsupported action space type: {type(module.action_space)}. "
                "Only Discrete and Box action spaces are supported."
            )
        total = parts.actor + parts.critic[0] + parts.temperature
        for twin in parts.critic[1:]:
            total = total + twin
        parts = losses.with_policy_term(parts, term)
        if term is not None:
            total = total + term
        self._log_sac_step(module_id, parts, term, log_prob, q_logged)
        self._log_direction_metrics(module_id, batch, fwd_out)
        self._temp_losses[(module_id, POLICY_LOSS_KEY)] = parts.actor
        self._temp_losses[(module_id, QF_LOSS_KEY)] = parts.critic[0]
        self._temp_losses[(module_id, ALPHA_LOSS_KEY)] = parts.temperature
        if len(parts.critic) > 1:
            self._temp_losses[(module_id, QF_TWIN_LOSS_KEY)] = parts.critic[1]
        return total

    def _log_sac_step(
        self,
        module_id: ModuleID,
        parts: losses.SACLosses,
        term: torch.Tensor | None,
        log_prob: torch.Tensor,
        q: torch.Tensor,
    ) -> None:
        """RLlib's SAC metrics (the TD errors as an item series, the rest ``window=1``), plus
        the §VI.E policy term."""
        self.metrics.log_value(
            key=(module_id, TD_ERROR_KEY), value=parts.td_error, reduce="item_series"
        )
        values: dict[str, Any] = {
            POLICY_LOSS_KEY: parts.actor,
            QF_LOSS_KEY: parts.critic[0],
            ALPHA_LOSS_KEY: parts.temperature,
            "alpha_value": parts.alpha[0],
            "log_alpha_value": torch.log(parts.alpha)[0],
            "target_entropy": self.target_entropy[module_id],
            LOGPS_KEY: torch.mean(log_prob),
            QF_MEAN_KEY: torch.mean(q),
            QF_MAX_KEY: torch.max(q),
            QF_MIN_KEY: torch.min(q),
            TD_ERROR_MEAN_KEY: torch.mean(parts.td_error),
        }
        if len(parts.critic) > 1:
            values[QF_TWIN_LOSS_KEY] = parts.critic[1]
        if term is not None:
            values[metrics.SAC_POLICY_PENALTY] = term
        self.metrics.log_dict(values, key=module_id, window=1)

    @override(SACTorchLearner)
    def apply_gradients(self, gradients_dict: ParamDict) -> None:
        """The optimizer steps after one finiteness check over all gradients
        (:func:`~bidirpen_ray.algorithms.optim_utils.checked_gradients`); learning-rate
        schedules take RLlib's own path."""
        if self._lr_scheduler_classes is not None:
            super().apply_gradients(gradients_dict)
            return
        if not checked_gradients(
            self._params, gradients_dict, skip_non_finite=self.config.torch_skip_nan_gradients
        ):
            return
        for module_id, optimizer_names in self._module_optimizers.items():
            for optimizer_name in optimizer_names:
                self.get_optimizer(module_id, optimizer_name).step()

    @override(SACTorchLearner)
    def after_gradient_based_update(self, *, timesteps: dict[str, Any]) -> None:
        """RLlib's target-network schedule (every ``target_network_update_freq`` env steps,
        Polyak with ``tau``), the average taken by foreach kernels
        (:func:`~bidirpen_ray.algorithms.optim_utils.polyak_weighted_sum_`, RLlib's rounding)."""
        # The learning-rate schedules (what DQN's version calls first), then the targets.
        TorchLearner.after_gradient_based_update(self, timesteps=timesteps)
        timestep = timesteps.get(NUM_ENV_STEPS_SAMPLED_LIFETIME, 0)
        for module_id, module in self.module._rl_modules.items():
            config = self.config.get_config_for_module(module_id)
            due = (
                timestep - self.last_update_ts_by_mid[module_id]
                >= config.target_network_update_freq
            )
            if not due or not isinstance(module.unwrapped(), TargetNetworkAPI):
                continue
            for main_net, target_net in module.unwrapped().get_target_network_pairs():
                polyak_weighted_sum_(main_net, target_net, config.tau)
            self.metrics.log_value((module_id, NUM_TARGET_UPDATES), 1, reduce="lifetime_sum")
            self.last_update_ts_by_mid[module_id] = timestep
            self.metrics.log_value((module_id, LAST_TARGET_UPDATE_TS), timestep, reduce="max")

    @override(SACTorchLearner)
    def _get_target_entropy(self, module_id: ModuleID) -> Any:
        """``target_entropy: auto``: −|A|/2 for continuous actions (RFCL's ManiSkill default),
        RLlib's own choice otherwise."""
        target = self.config.get_config_for_module(module_id).target_entropy
        space = self._module_spec.module_specs[module_id].action_space
        if (target is None or target == "auto") and isinstance(space, gym.spaces.Box):
            return -float(np.prod(space.shape)) / 2.0
        return super()._get_target_entropy(module_id)

    def continuous_policy_term(
        self, dist_inputs: torch.Tensor, transitions: losses.Transitions
    ) -> torch.Tensor | None:
        """Batch mean of ρ · E_π[P_total] for continuous actions (§VI.E), or None where the
        term is inactive."""
        if not self.policy_penalty_active or self.penalty is None or self._action_box is None:
            return None
        return losses.continuous_policy_term(
            dist_inputs, transitions, self.penalty, self._action_box
        )

    def discrete_policy_term(
        self, action_probs: torch.Tensor, transitions: losses.Transitions
    ) -> torch.Tensor | None:
        """Batch mean of ρ · E_π[P_total] (§VI.E), or None where the term is inactive."""
        if not self.policy_penalty_active or self.penalty is None:
            return None
        return losses.discrete_policy_term(action_probs, transitions, self.penalty)

    def _log_direction_metrics(
        self, module_id: ModuleID, batch: dict[str, Any], fwd_out: dict[str, TensorType]
    ) -> None:
        """Share of reverse transitions, mean Q(s, a) per direction, mean stored p_t."""
        reverse = batch[IS_REVERSE] > 0.5
        values: dict[str, Any] = {metrics.SAC_BATCH_REVERSE_FRACTION: reverse.float().mean()}
        q = fwd_out[QF_PREDS]
        if q.dim() == 2:  # discrete: Q(s, ·) → Q(s, a_t)
            q = losses.taken_action_values(q, batch[Columns.ACTIONS])
        q = q.detach()
        if bool(reverse.any()):
            values[metrics.SAC_QF_MEAN_REVERSE] = q[reverse].mean()
        if bool((~reverse).any()):
            values[metrics.SAC_QF_MEAN_FORWARD] = q[~reverse].mean()
        if self.penalty is not None:
            values[metrics.SAC_BATCH_STEP_PENALTY] = batch[STEP_PENALTY].float().mean()
        self.metrics.log_dict(values, key=module_id, window=1)
