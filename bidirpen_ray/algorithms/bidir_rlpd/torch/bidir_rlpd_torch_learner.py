"""Learner of RLPD (Ball et al. 2023 "Efficient Online RL with Offline Data"; §VI.B).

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

Kept off the per-step path, measured with ``scripts/bench_sac_update.py`` (docs/benchmarks.md):
RLlib's ``apply_gradients`` checks every gradient tensor with its own ``isfinite().all()`` (one
synchronising check per parameter), here one check covers all of them; Polyak is one
``torch._foreach_lerp_``; and the diagnostics (losses, Q statistics, batch shares -- all
``window=1`` values, of which only the last survives the reduce) are logged on the last gradient
step of each ``update()`` call only, with the step counters summed over the call.

The paper's distillation objective ``KL(π_teacher ‖ π_θ) − λ P_total`` (§VI.B) is read as RLPD's
RL objective on demonstration + online data: the demos play the teacher, entering through the
symmetric batches; P_total enters through r' and the policy term. With ``distill_weight`` β > 0
the KL is also there literally: for the demonstrator as teacher, ``E_{s,a∼teacher}[KL(π_teacher ‖
π_θ)] = E[−log π_θ(a|s)] + const``, so β times the mean negative log-likelihood of the batch's
demo actions joins the actor loss (demo actions are clipped to ``1 − DISTILL_ACTION_MARGIN`` of
the box, where the tanh squash is invertible). For continuous actions the scale is held fixed in
that term (the gradient reaches the location only): SAC's temperature keeps the entropy at its
target, and a term that also narrowed σ made α climb steadily (1.0 → 1.37 in 3k PushCube updates).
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
from ray.rllib.core.learner.learner import POLICY_LOSS_KEY, Learner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import ALL_MODULES, NUM_TARGET_UPDATES
from ray.rllib.utils.typing import ModuleID, ParamDict, TensorType

from bidirpen_ray import metrics
from bidirpen_ray.algorithms.bidir_rlpd.torch.bidir_rlpd_torch_rl_module import (
    LOGP_NEXT,
    QF_ENSEMBLE_PREDS,
    QF_ENSEMBLE_TARGET_NEXT,
)
from bidirpen_ray.algorithms.bidir_sac.torch.bidir_sac_torch_learner import BidirSACTorchLearner
from bidirpen_ray.connectors.add_info_column_to_batch import IS_DEMO

ALPHA_LOSS_KEY = "alpha_loss"
#: Demo actions are clipped this far (as a share of the half-width) inside the action box before
#: ``log π``: the tanh squash is not invertible on the boundary, and motion-planning demos sit on
#: it (PushCube's gripper action is exactly 1).
DISTILL_ACTION_MARGIN = 1e-3
logger = logging.getLogger(__name__)


def polyak(main_net: torch.nn.Module, target_net: torch.nn.Module, tau: float) -> None:
    """θ' ← (1 − τ) θ' + τ θ for every parameter, as one fused ``_foreach_lerp_`` (RLlib's
    ``update_target_network`` makes a state-dict copy per call)."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target_net.parameters()), list(main_net.parameters()), tau)


def subset_min_target(
    target_all: torch.Tensor, subset_size: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``min_{i∈𝒵} Q'_i``: the minimum over a uniformly random subset 𝒵 of the members (axis 0)
    of size ``subset_size`` (REDQ, Chen et al. 2021; RLPD's M = 2)."""
    subset = torch.randperm(target_all.shape[0], generator=generator, device=target_all.device)
    return target_all[subset[:subset_size]].min(dim=0).values


class BidirRLPDTorchLearner(BidirSACTorchLearner):
    """RLPD's ensemble critic, UTD and actor schedule on top of the BidirSAC learner's penalty
    parts; discrete and continuous (Box) actions."""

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
        self.gradient_steps += 1
        self._update_actor = self.gradient_steps % int(config.actor_update_every) == 0
        alpha = torch.exp(self.curr_log_alpha[module_id])

        # 1. Critic: REDQ target from a random subset of the target ensemble.
        q_all = fwd_out[QF_ENSEMBLE_PREDS]  # [E, B, A] discrete, [E, B] continuous
        next_q = subset_min_target(fwd_out[QF_ENSEMBLE_TARGET_NEXT], config.critic_subset_size)
        if module.discrete:
            probs_next = fwd_out[ACTION_PROBS_NEXT]
            soft = next_q
            if config.backup_entropy:
                soft = next_q - alpha.detach() * fwd_out[ACTION_LOG_PROBS_NEXT]
            next_v = (probs_next * soft).sum(-1)
            actions = batch[Columns.ACTIONS].to(dtype=torch.int64)
            index = actions.view(1, -1, 1).expand(q_all.shape[0], -1, 1)
            q_taken = q_all.gather(-1, index).squeeze(-1)  # [E, B]
        else:
            next_v = next_q
            if config.backup_entropy:
                next_v = next_q - alpha.detach() * fwd_out[LOGP_NEXT]
            q_taken = q_all
        not_done = 1.0 - batch[Columns.TERMINATEDS].float()
        n_step = batch.get("n_step", 1)
        target = (batch[Columns.REWARDS] + config.gamma**n_step * not_done * next_v).detach()
        squared = (q_taken - target) ** 2
        if "weights" in batch:
            squared = batch["weights"].to(q_taken.dtype) * squared
        critic_loss = squared.mean()
        self._temp_losses[(module_id, QF_LOSS_KEY)] = critic_loss
        self._call_counts["critic"] += 1
        self._call_counts["actor"] += int(self._update_actor)
        if self._log_now:
            self._log_critic_step(module_id, batch, q_taken, target, critic_loss)
        if not self._update_actor:
            return critic_loss
        return critic_loss + self._actor_and_alpha_losses(module_id, module, batch, fwd_out, config)

    def _log_critic_step(
        self,
        module_id: ModuleID,
        batch: dict[str, Any],
        q_taken: torch.Tensor,
        target: torch.Tensor,
        critic_loss: torch.Tensor,
    ) -> None:
        critic_stats = {
            QF_LOSS_KEY: critic_loss,
            QF_MEAN_KEY: q_taken.mean(),
            QF_MAX_KEY: q_taken.max(),
            QF_MIN_KEY: q_taken.min(),
            TD_ERROR_MEAN_KEY: (q_taken.mean(0) - target).abs().mean(),
        }
        if IS_DEMO in batch:
            critic_stats[metrics.RLPD_BATCH_DEMO_FRACTION] = batch[IS_DEMO].float().mean()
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
        fwd_out: dict[str, Any],
        config: Any,
    ) -> TensorType:
        """2. Actor on the ensemble mean, plus §VI.E's policy penalty; then the temperature."""
        alpha = torch.exp(self.curr_log_alpha[module_id])
        q_all = fwd_out[QF_ENSEMBLE_PREDS]
        if module.discrete:
            probs, log_probs = fwd_out[ACTION_PROBS], fwd_out[ACTION_LOG_PROBS]
            q_mean = q_all.mean(0).detach()
            policy_loss = (probs * (alpha.detach() * log_probs - q_mean)).sum(-1).mean()
            term = self.policy_penalty_term(batch, probs)
            logp = (probs * log_probs).sum(-1)  # −entropy per state
        else:
            logits = fwd_out[Columns.ACTION_DIST_INPUTS]
            dist = module.get_train_action_dist_cls().from_logits(logits)
            actions_pi, logp = dist.rsample_and_logp()
            q_pi = module.q_for_actor(batch[Columns.OBS], actions_pi).mean(0)
            policy_loss = (alpha.detach() * logp - q_pi).mean()
            term = self.continuous_policy_penalty_term(batch, logits)
        if term is not None:
            policy_loss = policy_loss + term
        distill = self._distill_loss(module, config, batch, fwd_out)
        if distill is not None:
            policy_loss = policy_loss + distill
        alpha_loss = -torch.mean(
            self.curr_log_alpha[module_id] * (logp.detach() + self.target_entropy[module_id])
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
    def _distill_loss(
        module: Any, config: Any, batch: dict[str, Any], fwd_out: dict[str, Any]
    ) -> torch.Tensor | None:
        """§VI.B: ``β · mean_{demo rows} −log π(a_demo|s)`` (module docstring); None when β is 0
        or the batch has no demo rows."""
        beta = float(config.distill_weight)
        if beta <= 0 or IS_DEMO not in batch:
            return None
        demo = batch[IS_DEMO] > 0.5
        if not bool(demo.any()):
            return None
        actions = batch[Columns.ACTIONS][demo]
        if module.discrete:
            log_probs = fwd_out[ACTION_LOG_PROBS][demo]
            nll = -log_probs.gather(-1, actions.to(torch.int64).view(-1, 1)).squeeze(-1)
        else:
            loc, log_std = fwd_out[Columns.ACTION_DIST_INPUTS][demo].chunk(2, -1)
            # The teacher moves the location only: with the scale in the gradient the NLL would
            # shrink σ below SAC's target entropy, and α would rise without bound to undo it.
            logits = torch.cat([loc, log_std.detach()], -1)
            dist = module.get_train_action_dist_cls().from_logits(logits)
            low, high = dist.low, dist.high
            half = (torch.as_tensor(high) - torch.as_tensor(low)) / 2.0
            middle = (torch.as_tensor(high) + torch.as_tensor(low)) / 2.0
            bound = half * (1.0 - DISTILL_ACTION_MARGIN)
            inside = torch.clamp(actions.to(logits.dtype) - middle, -bound, bound) + middle
            nll = -dist.logp(inside)
        return beta * nll.mean()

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
        losses = []
        for module_id in set(loss_per_module) - {ALL_MODULES}:
            for optim_name, _ in self.get_optimizers_for_module(module_id):
                loss = self._temp_losses.pop((module_id, f"{optim_name}_loss"), None)
                if loss is not None:
                    losses.append(loss)
        self._temp_losses.clear()
        if not losses:
            return {}
        torch.stack(losses).sum().backward()
        return {pid: p.grad for pid, p in self._params.items() if p.grad is not None}

    @override(BidirSACTorchLearner)
    def apply_gradients(self, gradients_dict: ParamDict) -> None:
        """The optimizer steps, then this step's Polyak update of the target ensemble.

        RLlib's version checks each gradient with its own ``isfinite().all()``; here one check
        over all gradient norms decides, with RLlib's semantics: non-finite gradients are
        zeroed (``torch_skip_nan_gradients`` off) or the step is skipped (on). Learning-rate
        schedules take RLlib's own path.
        """
        if self._lr_scheduler_classes is not None:
            super().apply_gradients(gradients_dict)
        else:
            grads = list(gradients_dict.values())
            finite = bool(torch.isfinite(torch.stack(torch._foreach_norm(grads))).all())
            if not finite and self.config.torch_skip_nan_gradients:
                logger.warning("non-finite gradients: this gradient step is skipped")
                return
            for pid, grad in gradients_dict.items():
                self._params[pid].grad = grad if finite else torch.nan_to_num(grad)
            for module_id, optimizer_names in self._module_optimizers.items():
                for optimizer_name in optimizer_names:
                    self.get_optimizer(module_id, optimizer_name).step()
        for module_id, module in self.module._rl_modules.items():
            tau = self.config.get_config_for_module(module_id).tau
            for main_net, target_net in module.unwrapped().get_target_network_pairs():
                polyak(main_net, target_net, tau)
            if self._log_now:
                self.metrics.log_value(
                    (module_id, NUM_TARGET_UPDATES), self._target_updates + 1, reduce="lifetime_sum"
                )
                self._target_updates = 0
            else:
                self._target_updates += 1

    @override(BidirSACTorchLearner)
    def after_gradient_based_update(self, *, timesteps: dict[str, Any]) -> None:
        # Targets moved once per gradient step in apply_gradients; skip DQN's once-per-call
        # update, keep the base Learner's (schedulers).
        Learner.after_gradient_based_update(self, timesteps=timesteps)
