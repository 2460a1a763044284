"""Learner of RLPD (Ball et al. 2023 "Efficient Online RL with Offline Data"; §VI.B): an adapter
from RLlib's batches to the pure losses of :mod:`~bidirpen_ray.algorithms.bidir_rlpd.losses` and
:mod:`~bidirpen_ray.algorithms.bidir_sac.losses` (docs/method.md §VI.B, §VI.E).

One gradient step per minibatch; :class:`~bidirpen_ray.algorithms.bidir_rlpd.BidirRLPD` hands
the learner ``n`` minibatches at once (``utd_ratio`` updates per env step, fractional allowed), so
one ``update()`` call takes ``n`` steps. Per step:

1. Critic (every step), SAC with a REDQ-style target: a random subset 𝒵 of ``critic_subset_size``
   target members, ``Q̂'(s', a') = min_{i∈𝒵} Q'_i(s', a')`` and

   * continuous: ``y = r' + γ^n (1 − d) (Q̂'(s', a') − [α log π(a'|s')])``, a' ∼ π(·|s'),
   * discrete: ``y = r' + γ^n (1 − d) Σ_a' π(a'|s') (Q̂'(s', a') − [α log π(a'|s')])``,

   the bracket only with ``backup_entropy`` (RFCL's ManiSkill configs leave it out). Every member
   regresses on y with the mean squared error. r' is the stored, penalty-shaped reward (demos were
   shaped by the same penalty, so both halves of the batch agree).
2. Actor and temperature, every ``actor_update_every``-th step:
   ``J_π = E_s E_{ã∼π} [α log π(ã|s) − mean_i Q_i(s, ã)] + ρ · E_π[P_total]`` -- the ensemble
   mean (critic parameters detached, so only ã carries the gradient), plus §VI.E's policy penalty
   (:mod:`~bidirpen_ray.algorithms.bidir_sac.policy_penalty`), plus, with ``distill_weight`` β >
   0, §VI.B's distillation term ``β · E_{(s, a)∈demo rows}[−log π(a|s)]`` (see below); α is
   tuned towards the target entropy (−|A|/2 for continuous actions under ``target_entropy:
   auto``).
3. Polyak update of every target member after the step's optimizer steps (τ), so ``n`` steps in
   one call also make ``n`` target updates.

Kept off the per-step path, measured with ``scripts/bench_sac_learner.py`` (docs/benchmarks.md,
"SAC/RLPD update rate"; docs/experiments/2026-12-16-rlpd-learner-update-rate.md,
"The learner, step by step"): one finiteness check covers all gradients and Polyak is one
``torch._foreach_lerp_`` (:mod:`~bidirpen_ray.algorithms.optim_utils`); and the diagnostics (losses,
Q statistics, batch shares -- all ``window=1`` values, of which only the last survives the reduce)
are logged on the last gradient step of each ``update()`` call only, with the step counters summed
over the call.

The paper's distillation objective ``KL(π_teacher ‖ π_θ) − λ P_total`` (§VI.B) is read as RLPD's
RL objective on demonstration + online data: the demos play the teacher, entering through the
symmetric batches; P_total enters through r' and the policy term. With ``distill_weight`` β > 0
the KL is also there literally: for the demonstrator as teacher, ``E_{s,a∼teacher}[KL(π_teacher ‖
π_θ)] = E[−log π_θ(a|s)] + const``, so β times the mean negative log-likelihood of the batch's
demo actions joins the actor loss (:mod:`~bidirpen_ray.algorithms.bidir_rlpd.losses`: demo
actions are clipped to ``1 − DISTILL_ACTION_MARGIN`` of the box, where the tanh squash is
invertible). For continuous actions the scale is held fixed in that term (the gradient reaches
the location only): SAC's temperature keeps the entropy at its target, and a term that also
narrowed σ made α climb steadily (1.0 → 1.37 in 3k PushCube updates).
"""

from __future__ import annotations

import logging
import math
from typing import Any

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
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.learner import POLICY_LOSS_KEY
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import ALL_MODULES, NUM_TARGET_UPDATES
from ray.rllib.utils.typing import ModuleID, ParamDict, TensorType

from bidirpen_ray import metrics
from bidirpen_ray.algorithms.bidir_rlpd import losses as rlpd_losses
from bidirpen_ray.algorithms.bidir_rlpd.torch.bidir_rlpd_torch_rl_module import (
    LOGP_NEXT,
    QF_ENSEMBLE_PREDS,
    QF_ENSEMBLE_TARGET_NEXT,
)
from bidirpen_ray.algorithms.bidir_sac import losses
from bidirpen_ray.algorithms.bidir_sac.torch.bidir_sac_torch_learner import (
    ALPHA_LOSS_KEY,
    BidirSACTorchLearner,
    transitions_from_batch,
)
from bidirpen_ray.algorithms.optim_utils import checked_gradients, polyak_lerp_
from bidirpen_ray.config.schema import RLPDConfig

logger = logging.getLogger(__name__)


class BidirRLPDTorchLearner(BidirSACTorchLearner):
    """RLPD's ensemble critic, UTD and actor schedule on top of the BidirSAC learner's penalty
    parts; discrete and continuous (Box) actions. Its settings are ``config.rlpd``
    (the experiment's ``algorithm.rlpd``)."""

    @override(BidirSACTorchLearner)
    def build(self) -> None:
        super().build()
        self.gradient_steps = 0
        self._update_actor = True
        #: Gradient steps left in the current ``update()`` call (diagnostics on the last one).
        self._steps_left = 0
        self._call_counts = {"critic": 0, "actor": 0}
        self._last_actor_stats: dict[str, Any] = {}
        self._target_updates = 0

    @override(BidirSACTorchLearner)
    def update(self, *args: Any, **kwargs: Any) -> Any:
        """RLlib's ``Learner.update``, knowing how many minibatch steps the call makes."""
        size = kwargs.get("minibatch_size")
        data = kwargs.get("training_data")
        batch = kwargs.get("batch")
        if batch is None and data is not None:
            batch = data.batch
        count = len(batch) if batch is not None else 0
        self._steps_left = math.ceil(count / size) if size and count else 1
        self._call_counts = {"critic": 0, "actor": 0}
        return super().update(*args, **kwargs)

    @property
    def _log_now(self) -> bool:
        return self._steps_left <= 1

    @override(BidirSACTorchLearner)
    def configure_optimizers_for_module(self, module_id: ModuleID, config: Any = None) -> None:
        module = self._module[module_id]
        # One Adam over all members: each member's loss term touches only its own slice of the
        # stacked weights, and Adam is per-element, so this equals one optimizer per member.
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

    def rlpd_loss(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        """Critic loss, plus actor and α losses on actor steps (module docstring)."""
        module = self._module[module_id].unwrapped()
        settings: RLPDConfig = config.rlpd
        self.gradient_steps += 1
        self._update_actor = self.gradient_steps % settings.actor_update_every == 0
        alpha = torch.exp(self.curr_log_alpha[module_id])
        transitions = transitions_from_batch(batch, config.gamma)

        # 1. Critic: REDQ target from a random subset of the target ensemble.
        if module.discrete:
            policy = losses.DiscretePolicy(
                fwd_out[ACTION_PROBS],
                fwd_out[ACTION_LOG_PROBS],
                fwd_out[ACTION_PROBS_NEXT],
                fwd_out[ACTION_LOG_PROBS_NEXT],
            )
            critic = rlpd_losses.discrete_ensemble_critic_loss(
                fwd_out[QF_ENSEMBLE_PREDS],
                fwd_out[QF_ENSEMBLE_TARGET_NEXT],
                policy,
                transitions,
                alpha,
                subset_size=settings.critic_subset_size,
                backup_entropy=settings.backup_entropy,
            )
        else:
            critic = rlpd_losses.continuous_ensemble_critic_loss(
                fwd_out[QF_ENSEMBLE_PREDS],
                fwd_out[QF_ENSEMBLE_TARGET_NEXT],
                fwd_out[LOGP_NEXT],
                transitions,
                alpha,
                subset_size=settings.critic_subset_size,
                backup_entropy=settings.backup_entropy,
            )
        self._temp_losses[(module_id, QF_LOSS_KEY)] = critic.loss
        self._call_counts["critic"] += 1
        self._call_counts["actor"] += int(self._update_actor)
        if self._log_now:
            self._log_critic_step(module_id, transitions, critic)
        if not self._update_actor:
            return critic.loss
        actor_and_alpha = self._actor_and_alpha_losses(
            module_id, module, batch, transitions, fwd_out, settings, alpha
        )
        return critic.loss + actor_and_alpha

    def _log_critic_step(
        self,
        module_id: ModuleID,
        transitions: losses.Transitions,
        critic: rlpd_losses.EnsembleCriticLoss,
    ) -> None:
        q_taken, target = critic.q_taken, critic.target
        critic_stats = {
            QF_LOSS_KEY: critic.loss,
            QF_MEAN_KEY: q_taken.mean(),
            QF_MAX_KEY: q_taken.max(),
            QF_MIN_KEY: q_taken.min(),
            TD_ERROR_MEAN_KEY: (q_taken.mean(0) - target).abs().mean(),
        }
        if transitions.is_demo is not None:
            critic_stats[metrics.RLPD_BATCH_DEMO_FRACTION] = transitions.is_demo.float().mean()
        self.metrics.log_dict(critic_stats, key=module_id, window=1)
        for name, key in (
            ("critic", metrics.RLPD_CRITIC_UPDATES),
            ("actor", metrics.RLPD_ACTOR_UPDATES),
        ):
            if self._call_counts[name]:
                self.metrics.log_value(
                    (module_id, key), self._call_counts[name], reduce="lifetime_sum"
                )
        self._call_counts = {"critic": 0, "actor": 0}

    def _actor_and_alpha_losses(
        self,
        module_id: ModuleID,
        module: Any,
        batch: dict[str, Any],
        transitions: losses.Transitions,
        fwd_out: dict[str, Any],
        settings: RLPDConfig,
        alpha: torch.Tensor,
    ) -> TensorType:
        """2. Actor on the ensemble mean, plus §VI.E's policy penalty and §VI.B's distillation
        term; then the temperature."""
        q_all = fwd_out[QF_ENSEMBLE_PREDS]
        if module.discrete:
            probs, log_probs = fwd_out[ACTION_PROBS], fwd_out[ACTION_LOG_PROBS]
            policy_loss = losses.discrete_actor_loss(probs, log_probs, q_all.mean(0), alpha)
            term = self.discrete_policy_term(probs, transitions)
            logp = losses.expected_log_prob(probs, log_probs)  # −entropy per state
        else:
            logits = fwd_out[Columns.ACTION_DIST_INPUTS]
            dist = module.get_train_action_dist_cls().from_logits(logits)
            actions_pi, logp = dist.rsample_and_logp()
            q_pi = module.q_for_actor(batch[Columns.OBS], actions_pi).mean(0)
            policy_loss = losses.continuous_actor_loss(logp, q_pi, alpha)
            term = self.continuous_policy_term(logits, transitions)
        if term is not None:
            policy_loss = policy_loss + term
        distill = self.distill_loss(module, settings, transitions, fwd_out)
        if distill is not None:
            policy_loss = policy_loss + distill
        alpha_loss = losses.temperature_loss(
            self.curr_log_alpha[module_id], logp, self.target_entropy[module_id]
        )
        self._temp_losses[(module_id, POLICY_LOSS_KEY)] = policy_loss
        self._temp_losses[(module_id, ALPHA_LOSS_KEY)] = alpha_loss
        self._last_actor_stats = {
            POLICY_LOSS_KEY: policy_loss.detach(),
            ALPHA_LOSS_KEY: alpha_loss.detach(),
            "alpha_value": alpha[0].detach(),
            "target_entropy": self.target_entropy[module_id],
            LOGPS_KEY: logp.detach().mean(),
        }
        if term is not None:
            self._last_actor_stats[metrics.SAC_POLICY_PENALTY] = term.detach()
        if distill is not None:
            self._last_actor_stats[metrics.RLPD_DISTILL_LOSS] = distill.detach()
        return policy_loss + alpha_loss

    @staticmethod
    def distill_loss(
        module: Any,
        settings: RLPDConfig,
        transitions: losses.Transitions,
        fwd_out: dict[str, Any],
    ) -> torch.Tensor | None:
        """§VI.B: ``β · mean_{demo rows} −log π(a_demo|s)`` (module docstring); None when β is 0
        or the batch has no demo rows."""
        beta = float(settings.distill_weight)
        if module.discrete:
            return rlpd_losses.discrete_distill_loss(fwd_out[ACTION_LOG_PROBS], transitions, beta)
        return rlpd_losses.continuous_distill_loss(
            fwd_out[Columns.ACTION_DIST_INPUTS],
            transitions,
            beta,
            module.get_train_action_dist_cls().from_logits,
        )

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
        if self._log_now:
            self._log_direction_metrics(module_id, batch, fwd_out)
            if self._last_actor_stats:
                self.metrics.log_dict(self._last_actor_stats, key=module_id, window=1)
                self._last_actor_stats = {}
        self._steps_left -= 1
        return loss

    @override(BidirSACTorchLearner)
    def compute_gradients(
        self, loss_per_module: dict[ModuleID, TensorType], **kwargs: Any
    ) -> ParamDict:
        """Each optimizer's gradients from its own loss, in one backward pass.

        The three losses touch disjoint parameters (the actor's Q is read with detached critic
        parameters, α enters the other two detached), so one ``backward`` of their sum gives
        each parameter exactly its own loss's gradient. Optimizers without a loss this step
        (actor and α between actor steps) get no gradient, so Adam leaves them untouched.
        """
        for optim in self._optimizer_parameters:
            optim.zero_grad(set_to_none=True)
        losses_now = []
        for module_id in set(loss_per_module) - {ALL_MODULES}:
            for optim_name, _ in self.get_optimizers_for_module(module_id):
                loss = self._temp_losses.pop((module_id, f"{optim_name}_loss"), None)
                if loss is not None:
                    losses_now.append(loss)
        self._temp_losses.clear()
        if not losses_now:
            return {}
        torch.stack(losses_now).sum().backward()
        return {pid: p.grad for pid, p in self._params.items() if p.grad is not None}

    @override(BidirSACTorchLearner)
    def apply_gradients(self, gradients_dict: ParamDict) -> None:
        """The optimizer steps after one finiteness check over all gradients (RLlib's
        meaning of ``torch_skip_nan_gradients``,
        :func:`~bidirpen_ray.algorithms.optim_utils.checked_gradients`), then this step's
        Polyak update of the target ensemble (one ``torch._foreach_lerp_``); a skipped step
        moves no target. Learning-rate schedules take RLlib's own path for the step."""
        if self._lr_scheduler_classes is not None:
            TorchLearner.apply_gradients(self, gradients_dict)
        elif checked_gradients(
            self._params, gradients_dict, skip_non_finite=self.config.torch_skip_nan_gradients
        ):
            for module_id, optimizer_names in self._module_optimizers.items():
                for optimizer_name in optimizer_names:
                    self.get_optimizer(module_id, optimizer_name).step()
        else:
            return
        for module_id, module in self.module._rl_modules.items():
            tau = self.config.get_config_for_module(module_id).tau
            for main_net, target_net in module.unwrapped().get_target_network_pairs():
                polyak_lerp_(main_net, target_net, tau)
            if self._log_now:
                self.metrics.log_value(
                    (module_id, NUM_TARGET_UPDATES), self._target_updates + 1, reduce="lifetime_sum"
                )
                self._target_updates = 0
            else:
                self._target_updates += 1

    @override(BidirSACTorchLearner)
    def after_gradient_based_update(self, *, timesteps: dict[str, Any]) -> None:
        # Targets moved once per gradient step in apply_gradients; skip the SAC learner's
        # once-per-call update, keep the learning-rate schedules.
        TorchLearner.after_gradient_based_update(self, timesteps=timesteps)
