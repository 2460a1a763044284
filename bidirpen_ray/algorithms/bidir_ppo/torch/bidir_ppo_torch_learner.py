"""Learner of bidirectional-penalty PPO: L^{PPO-PEN} of §VI.A with dual value heads and β·KL.

Per update, top to bottom:

1. (learner connector, prepended in :meth:`build`) ``PenaltyRewardShaping`` turns every sampled
   episode's rewards into r'_t = r_t − ρ · p_t (§III.B); then PPO's own pieces pad the episodes,
   and ``add_direction_column()`` tags each row with its episode's direction.
2. GAE with the combined critic V_C = α V_F + (1 − α) V_R gives the modified advantages A'_t.
3. The loss (:mod:`~bidirpen_ray.algorithms.bidir_ppo.losses`, called in its order by
   :meth:`BidirPPOTorchLearner.compute_loss_for_module`): the clipped surrogate on A'_t, V_C on all
   value targets and each head on its own direction's, entropy bonus, PPO's adaptive KL to the old
   policy, and β · KL(π_θ ‖ π_target).

The paper's "− λ P_total" term of L^{PPO-PEN} is P_total of the sampled trajectories: it carries
no gradient w.r.t. θ by itself, so it acts through A'_t, which is exactly step 1.
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from ray.rllib.algorithms.ppo.ppo import (
    LEARNER_RESULTS_KL_KEY,
    LEARNER_RESULTS_VF_EXPLAINED_VAR_KEY,
    LEARNER_RESULTS_VF_LOSS_UNCLIPPED_KEY,
    PPOConfig,
)
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.connectors.learner import BatchIndividualItems
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.learner import ENTROPY_KEY, POLICY_LOSS_KEY, VF_LOSS_KEY
from ray.rllib.evaluation.postprocessing import Postprocessing
from ray.rllib.utils.annotations import override
from ray.rllib.utils.torch_utils import explained_variance
from ray.rllib.utils.typing import ModuleID

from bidirpen_ray import metrics
from bidirpen_ray.algorithms.bidir_ppo.losses import (
    PPOBatch,
    dual_critic_terms,
    kl_to_target,
    masked_mean,
    policy_terms,
    ppo_objective,
    single_critic_terms,
)
from bidirpen_ray.algorithms.bidir_ppo.target_policy import (
    TargetPolicy,
    demo_pairs,
    fit_target_policy,
)
from bidirpen_ray.algorithms.bidir_ppo.torch.dual_value_ppo_torch_rl_module import (
    DualValuePPOTorchRLModule,
)
from bidirpen_ray.algorithms.local_learner import limit_local_torch_threads
from bidirpen_ray.config.specs import learner_spec
from bidirpen_ray.connectors import IS_REVERSE, PenaltyRewardShaping, add_direction_column
from bidirpen_ray.demos.cache import load_run_demos
from bidirpen_ray.specs import KLTargetSpec, PenaltySpec

logger = logging.getLogger(__name__)


class BidirPPOTorchLearner(PPOTorchLearner):
    """PPO learner with in-pipeline penalty shaping, direction-wise critics and β·KL.

    Everything it reads comes from the run's :class:`~bidirpen_ray.specs.LearnerSpec`
    (``learner_config_dict``, :mod:`bidirpen_ray.config.specs`): ``penalty`` (None: off),
    ``beta`` and ``kl_target`` (π_target is fit to the demo file prepared on the driver; the
    learner builds no env).
    """

    #: Whether the penalty connector writes shaped rewards (False: PPO-Lagrangian's cost mode).
    shape_rewards = True

    @override(PPOTorchLearner)
    def build(self) -> None:
        super().build()
        limit_local_torch_threads(self.config)
        spec = learner_spec(self.config.learner_config_dict)
        self.learner_spec = spec
        self.penalty: PenaltySpec | None = spec.penalty
        self.beta = spec.beta
        if self._learner_connector is not None:
            if self.penalty is not None:
                # First in the pipeline: sees the episodes before PPO pads them with the
                # bootstrap step (AddOneTsToEpisodesAndTruncate: a later piece sees one extra step).
                self._learner_connector.prepend(
                    PenaltyRewardShaping(penalty=self.penalty, shape_rewards=self.shape_rewards)
                )
            self._learner_connector.insert_before(BatchIndividualItems, add_direction_column())
        self.target_policy: TargetPolicy | None = None
        if self.beta > 0:
            if spec.kl_target is None:
                raise ValueError(
                    f"β = {self.beta} > 0 but the LearnerSpec has no kl_target to fit π_target "
                    "with; build the config with bidirpen_ray.runtime.bridge.build_algorithm_config"
                )
            self.target_policy = self._fit_target_policy(spec.kl_target)

    def _fit_target_policy(self, spec: KLTargetSpec) -> TargetPolicy:
        """π_target by behaviour cloning on the experiment's demo file (made on the driver)."""
        module = next(iter(self.module.values()))
        demos = load_run_demos(spec.demos, require_env_states=False)
        observations, actions = demo_pairs(
            demos, len(demos.trajectories), module.observation_space, module.action_space
        )
        policy = fit_target_policy(
            observations,
            actions,
            module.action_space,
            hidden=spec.hidden_sizes,
            epochs=spec.settings.bc_epochs,
            lr=spec.settings.bc_lr,
            seed=self.config.seed or 0,
        )
        return policy.to(self._device)

    @override(PPOTorchLearner)
    def compute_loss_for_module(
        self,
        *,
        module_id: ModuleID,
        config: PPOConfig,
        batch: dict[str, Any],
        fwd_out: dict[str, Any],
    ) -> torch.Tensor:
        """RLlib batch → :class:`PPOBatch` → the loss functions of
        :mod:`~bidirpen_ray.algorithms.bidir_ppo.losses` (in their order) → RLlib's metrics."""
        module = self.module[module_id].unwrapped()
        ppo_batch = self.ppo_batch(module_id, module, batch)
        mask = ppo_batch.loss_mask
        dist_cls = module.get_train_action_dist_cls()
        current = dist_cls.from_logits(fwd_out[Columns.ACTION_DIST_INPUTS])
        previous = module.get_exploration_action_dist_cls().from_logits(
            batch[Columns.ACTION_DIST_INPUTS]
        )
        policy = policy_terms(
            ppo_batch,
            current,
            previous,
            clip_param=config.clip_param,
            use_kl_loss=config.use_kl_loss,
        )
        embeddings = fwd_out.get(Columns.EMBEDDINGS)
        if ppo_batch.is_reverse is not None:  # the dual critic (§III.C, Fig. 6)
            critic = dual_critic_terms(
                module.compute_direction_values(batch, embeddings),
                ppo_batch.is_reverse,
                ppo_batch.value_targets,
                alpha=module.alpha,
                vf_clip_param=config.vf_clip_param,
            )
        else:
            critic = single_critic_terms(
                module.compute_values(batch, embeddings=embeddings),
                ppo_batch.value_targets,
                vf_clip_param=config.vf_clip_param,
            )
        total = ppo_objective(
            policy,
            critic,
            mask,
            vf_loss_coeff=config.vf_loss_coeff,
            entropy_coeff=self.entropy_coeff_schedulers_per_module[module_id].get_current_value(),
            kl_coeff=self.curr_kl_coeffs_per_module[module_id] if config.use_kl_loss else None,
        )

        logged: dict[str, Any] = {}
        if self.target_policy is not None:
            # β · KL(π_θ ‖ π_target) (§III.B objective; §VI.A "PPO + KL").
            target = dist_cls.from_logits(self.target_policy(batch[Columns.OBS]))
            kl_target = kl_to_target(current, target, mask)
            total = total + self.beta * kl_target
            logged[metrics.KL_TARGET] = kl_target
        total = total + self.extra_loss(module_id, module, batch, fwd_out, mask, logged)

        self.metrics.log_dict(
            {
                POLICY_LOSS_KEY: -masked_mean(policy.surrogate, mask),
                VF_LOSS_KEY: masked_mean(critic.vf_loss_clipped, mask),
                LEARNER_RESULTS_VF_LOSS_UNCLIPPED_KEY: masked_mean(critic.vf_loss, mask),
                LEARNER_RESULTS_VF_EXPLAINED_VAR_KEY: explained_variance(
                    ppo_batch.value_targets, critic.values
                ),
                ENTROPY_KEY: masked_mean(policy.entropy, mask),
                LEARNER_RESULTS_KL_KEY: policy.kl_old,
                **logged,
            },
            key=module_id,
            window=1,
        )
        return total

    def ppo_batch(self, module_id: ModuleID, module: Any, batch: dict[str, Any]) -> PPOBatch:
        """The loss's view of an RLlib module batch; ``is_reverse`` (from the direction column,
        :func:`~bidirpen_ray.connectors.add_direction_column`) for the dual-value module only."""
        dual = isinstance(module, DualValuePPOTorchRLModule)
        return PPOBatch(
            actions=batch[Columns.ACTIONS],
            old_logp=batch[Columns.ACTION_LOGP],
            advantages=self.policy_advantages(module_id, batch),
            value_targets=batch[Postprocessing.VALUE_TARGETS],
            loss_mask=batch.get(Columns.LOSS_MASK),
            is_reverse=batch[IS_REVERSE] > 0.5 if dual else None,
        )

    def policy_advantages(self, module_id: ModuleID, batch: dict[str, Any]) -> torch.Tensor:
        """The advantages the surrogate uses: A'_t from GAE on the shaped rewards."""
        advantages: torch.Tensor = batch[Postprocessing.ADVANTAGES]
        return advantages

    def extra_loss(
        self,
        module_id: ModuleID,
        module: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, Any],
        loss_mask: torch.Tensor | None,
        logged: dict[str, Any],
    ) -> torch.Tensor:
        """Hook for subclasses (PPO-Lagrangian's cost critic); adds nothing here."""
        return torch.zeros((), device=self._device)
