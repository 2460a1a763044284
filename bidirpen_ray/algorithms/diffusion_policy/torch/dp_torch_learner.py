"""Learner of Diffusion Policy (Chi et al. 2023; §VI.C; DESIGN.md "Diffusion Policy and TD-MPC2").

Per gradient step on a batch of windows (:mod:`~bidirpen_ray.algorithms.diffusion_policy.windows`;
demos and, with self-imitation, successful rollouts):

* **Denoising loss** (DDPM, ε-prediction): ``L_ε = Σ_i w_i · mean_{k,d}(ε̂_i − ε_i)² / Σ_i w_i``,
  w_i the window's episode weight ``exp(−ρ · P_total / T)`` (1 with the penalty off: then it is
  the plain mean of Chi et al.).
* **Auxiliary off-reference term** (penalty on): on the denoised chunk
  ``x̂_0 = (x_t − √(1 − ᾱ_t) ε̂) / √ᾱ_t`` in action units, per chunk step k the smooth surrogate
  ``C_unused · σ((‖x̂_0,k − a*_k‖_∞ − tol) / κ)`` of §VI.D's off-reference term
  (:func:`~bidirpen_ray.penalties.smooth_unused_action_off_reference_continuous`;
  ``penalty.action_tolerance`` tol, ``algorithm.dp.aux_temperature`` κ), averaged over the chunk,
  times ᾱ_t (x̂_0 is a division by √ᾱ_t: at the noisiest steps its gradient would be ~1/√ᾱ_t, up
  to 2000 for T = 100; ᾱ_t bounds it), weighted by w_i over the windows that have a*, and scaled
  by ``ρ · ω_unused`` (the unused term's own scale in p_t). Off: no term.
* EMA: after every optimizer step the module's ``ema_net`` moves towards ``noise_net`` with Chi et
  al.'s warm-up decay (:func:`~bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module.
  ema_decay`).

The optimiser is AdamW (β = (0.95, 0.999), weight decay ``algorithm.dp.weight_decay``) as in Chi
et al.; the learning rate is ``algorithm.lr`` held constant (RLlib's schedules count sampled env
steps, which plain DP never samples).
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from ray.rllib.core.learner.learner import Learner
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import ModuleID, ParamDict, TensorType

from bidirpen_ray import penalties
from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module import (
    DIFFUSION_T,
    NOISE,
    NOISE_PRED,
    NOISY_ACTIONS,
    DiffusionPolicyTorchRLModule,
    ema_decay,
    update_ema,
)
from bidirpen_ray.algorithms.diffusion_policy.windows import (
    HAS_REFERENCE,
    IS_DEMO,
    REFERENCE_ACTIONS,
    WEIGHTS,
)
from bidirpen_ray.config.learner import learner_spec
from bidirpen_ray.specs import PenaltySpec

logger = logging.getLogger(__name__)

DENOISE_LOSS_KEY = "denoise_loss"
AUX_LOSS_KEY = "aux_off_reference"
WEIGHT_MEAN_KEY = "window_weight_mean"
DEMO_SHARE_KEY = "demo_share"
EMA_DECAY_KEY = "ema_decay"
#: ``update()`` keyword naming the training set's version: the learner keeps its Ray Data
#: iterator (and its place in the epoch) while the version stays the same.
DATASET_VERSION_KWARG = "dp_dataset_version"


def weighted_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``Σ w_i v_i / Σ w_i`` (0 when every weight is 0)."""
    total = weights.sum()
    return torch.where(total > 0, (weights * values).sum() / total.clamp_min(1e-12), 0.0 * total)


def denoising_loss(
    noise_pred: torch.Tensor, noise: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """``L_ε``: the weighted mean over windows of the per-window mean squared noise error."""
    per_window = ((noise_pred - noise) ** 2).flatten(1).mean(dim=1)
    return weighted_mean(per_window, weights)


def auxiliary_loss(
    module: DiffusionPolicyTorchRLModule,
    fwd_out: dict[str, Any],
    batch: dict[str, Any],
    penalty: PenaltySpec,
    temperature: float,
) -> torch.Tensor:
    """The off-reference term on x̂_0, before its scale ``ρ · ω_unused``: the penalty core's
    smooth unused-action term (C_unused included) averaged over the chunk, times ᾱ_t."""
    t = fwd_out[DIFFUSION_T]
    x0_hat = module.schedule.predict_x0(fwd_out[NOISY_ACTIONS], fwd_out[NOISE_PRED], t)
    chunk = module.denormalized_actions(x0_hat)
    per_window = penalties.smooth_unused_action_off_reference_continuous(
        chunk,
        batch[REFERENCE_ACTIONS],
        c_unused=penalty.c_unused,
        tol=penalty.action_tolerance,
        temperature=temperature,
    ).mean(dim=-1)
    abar = module.schedule.alphas_cumprod.to(chunk.dtype)[t]
    weights = batch[WEIGHTS] * batch[HAS_REFERENCE]
    return weighted_mean(abar * per_window, weights)


class DiffusionPolicyTorchLearner(TorchLearner):
    """Denoising loss, the penalty's auxiliary term, AdamW and EMA (see the module docstring)."""

    @override(TorchLearner)
    def build(self) -> None:
        super().build()
        self.penalty = learner_spec(self.config.learner_config_dict).penalty
        self._dataset_version: int | None = None

    @override(TorchLearner)
    def configure_optimizers_for_module(self, module_id: ModuleID, config: Any = None) -> None:
        module = self._module[module_id]
        params = list(module.noise_net.parameters())
        optimizer = torch.optim.AdamW(
            params, lr=config.lr, betas=(0.95, 0.999), weight_decay=config.weight_decay
        )
        self.register_optimizer(
            module_id=module_id, optimizer=optimizer, params=params, lr_or_lr_schedule=config.lr
        )

    @override(Learner)
    def _create_iterator_if_necessary(self, *, training_data: Any, **kwargs: Any) -> Any:
        # RLlib keeps the first data iterator it was given for good; DP's training set grows
        # with self-imitation, so a new version (a new dataset) replaces the iterator. Compared
        # by version, not by object: a remote learner unpickles a new object every call.
        version = kwargs.pop(DATASET_VERSION_KWARG, None)
        if version != self._dataset_version:
            self.release_data_iterator()
            self._dataset_version = version
        return super()._create_iterator_if_necessary(training_data=training_data, **kwargs)

    def release_data_iterator(self) -> None:
        """Close the Ray Data epoch iterator held since the last update (before Ray stops: a
        generator collected after ``ray.shutdown`` reports a stats-actor traceback)."""
        iterator: Any = getattr(self, "iterator", None)
        epoch_iterator = getattr(iterator, "_epoch_iterator", None)
        if epoch_iterator is not None and hasattr(epoch_iterator, "close"):
            epoch_iterator.close()
        self.iterator = None

    @override(TorchLearner)
    def compute_loss_for_module(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        module = self.module[module_id].unwrapped()
        weights = batch[WEIGHTS]
        loss = denoising_loss(fwd_out[NOISE_PRED], fwd_out[NOISE], weights)
        self.metrics.log_value((module_id, DENOISE_LOSS_KEY), loss.detach(), window=1)
        if self.penalty is not None and self.penalty.rho > 0:
            aux = auxiliary_loss(module, fwd_out, batch, self.penalty, config.aux_temperature)
            loss = loss + self.penalty.rho * self.penalty.omega_unused * aux
            self.metrics.log_value((module_id, AUX_LOSS_KEY), aux.detach(), window=1)
        self.metrics.log_value((module_id, WEIGHT_MEAN_KEY), weights.mean().detach(), window=1)
        self.metrics.log_value(
            (module_id, DEMO_SHARE_KEY), batch[IS_DEMO].mean().detach(), window=1
        )
        return loss

    @override(TorchLearner)
    def apply_gradients(self, gradients_dict: ParamDict) -> None:
        """The optimizer step, then the EMA step of every module."""
        super().apply_gradients(gradients_dict)
        for module_id, module in self.module._rl_modules.items():
            dp = module.unwrapped()
            if not isinstance(dp, DiffusionPolicyTorchRLModule):
                continue
            dp.ema_updates += 1
            decay = ema_decay(int(dp.ema_updates), power=self.config.ema_power)
            update_ema(dp.ema_net, dp.noise_net, decay)
            self.metrics.log_value((module_id, EMA_DECAY_KEY), decay, window=1)
