"""Learner of bidirectional-penalty SAC (§VI.E, Haarnoja et al. 2018).

Per update, top to bottom:

1. (learner connector, inserted in :meth:`build`) ``AddTransitionPenaltyToBatch`` tags each
   replayed transition with its episode's direction and adds its stored per-step penalty p and
   the optimal-action mask A*_s (or reference action a*) of its start state, all from the infos
   the ``EpisodeReplayBuffer`` keeps, as finished columns after RLlib's batching.
2. RLlib's SAC loss: the critic regresses on ``y_t = r'_t + γ^n E_{a'∼π}[Q_targ(s', a') −
   α log π(a'|s')]``, where r' = r − ρ·p was shaped on the EnvRunner (the "adjusted reward" of
   §VI.E), and the actor minimises ``E_s Σ_a π(a|s) (α log π(a|s) − min(Q_1, Q_2)(s, a))``.
3. §VI.E's ``+ P_total`` in J_π (discrete actions, ``policy_penalty`` on): the policy loss gets
   ``ρ · E_s[ω_D · ω_unused · C_unused · Σ_a π(a|s) · 1(a ∉ A*_s)]``; the deviation share of
   P_total depends on the next state only and is constant w.r.t. π, so it adds nothing
   (:mod:`~bidirpen_ray.algorithms.bidir_sac.policy_penalty`).
"""

from __future__ import annotations

import logging
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from ray.rllib.algorithms.sac.sac_learner import ACTION_PROBS, QF_PREDS
from ray.rllib.algorithms.sac.torch.sac_torch_learner import SACTorchLearner
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.learner import POLICY_LOSS_KEY
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import ModuleID, TensorType

from bidirpen_ray import metrics
from bidirpen_ray.algorithms.bidir_sac.policy_penalty import (
    continuous_sac_policy_penalty,
    normalised_reference_and_tolerance,
    policy_penalty_is_active,
    sac_policy_penalty,
)
from bidirpen_ray.algorithms.local_learner import limit_local_torch_threads
from bidirpen_ray.config.learner import learner_spec
from bidirpen_ray.connectors.add_info_column_to_batch import IS_REVERSE
from bidirpen_ray.connectors.add_transition_penalty_to_batch import (
    OPTIMAL_ACTIONS,
    REFERENCE_ACTION,
    STEP_PENALTY,
    AddTransitionPenaltyToBatch,
)
from bidirpen_ray.specs import PenaltySpec

logger = logging.getLogger(__name__)


class BidirSACTorchLearner(SACTorchLearner):
    """SAC learner with the §VI.E policy penalty and per-direction diagnostics.

    Reads the penalty of the run's :class:`~bidirpen_ray.specs.LearnerSpec` (None: off) and
    ``config.policy_penalty`` (:class:`~bidirpen_ray.algorithms.bidir_sac.BidirSACConfig`).
    """

    @override(SACTorchLearner)
    def build(self) -> None:
        super().build()
        limit_local_torch_threads(self.config)
        self.penalty: PenaltySpec | None = learner_spec(self.config.learner_config_dict).penalty
        self.policy_penalty_active = policy_penalty_is_active(
            self.penalty, bool(getattr(self.config, "policy_penalty", False))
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
        self._action_bounds: tuple[Any, Any] = (-1.0, 1.0)
        if not discrete and not getattr(self.config, "normalize_actions", True):
            self._action_bounds = (
                torch.as_tensor(action_space.low, dtype=torch.float32),
                torch.as_tensor(action_space.high, dtype=torch.float32),
            )
        self._env_bounds = (
            None
            if discrete
            else (
                torch.as_tensor(action_space.low, dtype=torch.float32),
                torch.as_tensor(action_space.high, dtype=torch.float32),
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
        loss = super().compute_loss_for_module(
            module_id=module_id, config=config, batch=batch, fwd_out=fwd_out
        )
        self._log_direction_metrics(module_id, batch, fwd_out)
        return loss

    @override(SACTorchLearner)
    def _compute_loss_for_module_discrete(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        total_loss = super()._compute_loss_for_module_discrete(
            module_id=module_id, config=config, batch=batch, fwd_out=fwd_out
        )
        term = self.policy_penalty_term(batch, fwd_out[ACTION_PROBS])
        return self._with_policy_term(module_id, total_loss, term)

    @override(SACTorchLearner)
    def _compute_loss_for_module_continuous(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        total_loss = super()._compute_loss_for_module_continuous(
            module_id=module_id, config=config, batch=batch, fwd_out=fwd_out
        )
        term = self.continuous_policy_penalty_term(batch, fwd_out[Columns.ACTION_DIST_INPUTS])
        return self._with_policy_term(module_id, total_loss, term)

    def _with_policy_term(
        self, module_id: ModuleID, total_loss: TensorType, term: torch.Tensor | None
    ) -> TensorType:
        """Add J_π's P_total (§VI.E) to the actor's own loss (its optimizer reads it in
        ``compute_gradients``) and to the total; unchanged where the term is inactive."""
        if term is None:
            return total_loss
        policy_loss = self._temp_losses[(module_id, POLICY_LOSS_KEY)] + term
        self._temp_losses[(module_id, POLICY_LOSS_KEY)] = policy_loss
        self.metrics.log_dict(
            {POLICY_LOSS_KEY: policy_loss, metrics.SAC_POLICY_PENALTY: term},
            key=module_id,
            window=1,
        )
        return total_loss + term

    @override(SACTorchLearner)
    def _get_target_entropy(self, module_id: ModuleID) -> Any:
        """``target_entropy: auto``: −|A|/2 for continuous actions (RFCL's ManiSkill default),
        RLlib's own choice otherwise."""
        target = self.config.get_config_for_module(module_id).target_entropy
        space = self._module_spec.module_specs[module_id].action_space
        if (target is None or target == "auto") and isinstance(space, gym.spaces.Box):
            return -float(np.prod(space.shape)) / 2.0
        return super()._get_target_entropy(module_id)

    def continuous_policy_penalty_term(
        self, batch: dict[str, Any], dist_inputs: torch.Tensor
    ) -> torch.Tensor | None:
        """Batch mean of ρ · E_π[P_total] for continuous actions (§VI.E), or None where the
        term is inactive."""
        if not self.policy_penalty_active or self.penalty is None or self._env_bounds is None:
            return None
        reference = batch[REFERENCE_ACTION].to(dist_inputs.dtype)
        low, high = self._action_bounds
        tol: float | torch.Tensor = self.penalty.action_tolerance
        if isinstance(low, float):  # normalised actions: a* and tol into [-1, 1]
            env_low, env_high = self._env_bounds
            finite = bool(torch.isfinite(env_low).all() and torch.isfinite(env_high).all())
            if finite and not (bool((env_low == -1).all()) and bool((env_high == 1).all())):
                reference, tol = normalised_reference_and_tolerance(
                    reference, self.penalty.action_tolerance, env_low, env_high
                )
        per_state = continuous_sac_policy_penalty(
            dist_inputs, reference, batch[IS_REVERSE], self.penalty, low, high, tol=tol
        )
        return per_state.mean()

    def policy_penalty_term(
        self, batch: dict[str, Any], action_probs: torch.Tensor
    ) -> torch.Tensor | None:
        """Batch mean of ρ · E_π[P_total] (§VI.E), or None where the term is inactive."""
        if not self.policy_penalty_active or self.penalty is None:
            return None
        per_state = sac_policy_penalty(
            action_probs, batch[OPTIMAL_ACTIONS], batch[IS_REVERSE], self.penalty
        )
        return per_state.mean()

    def _log_direction_metrics(
        self, module_id: ModuleID, batch: dict[str, Any], fwd_out: dict[str, TensorType]
    ) -> None:
        """Share of reverse transitions, mean Q(s, a) per direction, mean stored p_t."""
        reverse = batch[IS_REVERSE] > 0.5
        values: dict[str, Any] = {metrics.SAC_BATCH_REVERSE_FRACTION: reverse.float().mean()}
        q = fwd_out[QF_PREDS]
        if q.dim() == 2:  # discrete: Q(s, ·) → Q(s, a_t)
            actions = batch[Columns.ACTIONS].to(dtype=torch.int64).unsqueeze(-1)
            q = q.gather(dim=-1, index=actions).squeeze(-1)
        q = q.detach()
        if bool(reverse.any()):
            values[metrics.SAC_QF_MEAN_REVERSE] = q[reverse].mean()
        if bool((~reverse).any()):
            values[metrics.SAC_QF_MEAN_FORWARD] = q[~reverse].mean()
        if self.penalty is not None:
            values[metrics.SAC_BATCH_STEP_PENALTY] = batch[STEP_PENALTY].float().mean()
        self.metrics.log_dict(values, key=module_id, window=1)
