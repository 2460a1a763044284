"""Learner of Diffusion Policy (Chi et al. 2023; §VI.C; docs/method.md, "Diffusion Policy").

A thin adapter: per gradient step the RLlib batch of windows and the module's noise prediction
become :class:`~bidirpen_ray.algorithms.diffusion_policy.losses.Windows` and
:class:`~bidirpen_ray.algorithms.diffusion_policy.losses.NoisePrediction`, and
:func:`~bidirpen_ray.algorithms.diffusion_policy.losses.diffusion_policy_loss` computes the
weighted denoising loss and, with the penalty on, the auxiliary off-reference term
(``penalty.action_tolerance`` tol, ``algorithm.dp.aux_temperature`` κ); the parts go to RLlib's
metrics.

* EMA: after every optimizer step the module's ``ema_net`` moves towards ``noise_net`` with Chi et
  al.'s warm-up decay (:func:`~bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module.
  ema_decay`, ``algorithm.dp.ema_power``).

The optimiser is AdamW (β = (0.95, 0.999), weight decay ``algorithm.dp.weight_decay``) as in Chi
et al.; the learning rate is ``algorithm.dp.lr`` (RLlib's ``lr``) held constant (RLlib's schedules
count sampled env steps, which plain DP never samples).
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from ray.rllib.core.learner.learner import Learner
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import ModuleID, ParamDict, TensorType

from bidirpen_ray.algorithms.diffusion_policy.losses import (
    NoisePrediction,
    Windows,
    diffusion_policy_loss,
)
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
    ACTIONS,
    HAS_REFERENCE,
    IS_DEMO,
    OBS,
    REFERENCE_ACTIONS,
    WEIGHTS,
)
from bidirpen_ray.config.specs import learner_spec

logger = logging.getLogger(__name__)

DENOISE_LOSS_KEY = "denoise_loss"
AUX_LOSS_KEY = "aux_off_reference"
WEIGHT_MEAN_KEY = "window_weight_mean"
DEMO_SHARE_KEY = "demo_share"
EMA_DECAY_KEY = "ema_decay"
#: ``update()`` keyword naming the training set's version: the learner keeps its Ray Data
#: iterator (and its place in the epoch) while the version stays the same.
DATASET_VERSION_KWARG = "dp_dataset_version"


def windows_of(batch: dict[str, Any]) -> Windows:
    """The RLlib batch of windows as the losses' typed batch (the same tensors)."""
    return Windows(
        obs=batch[OBS],
        actions=batch[ACTIONS],
        reference_actions=batch[REFERENCE_ACTIONS],
        has_reference=batch[HAS_REFERENCE],
        weights=batch[WEIGHTS],
        is_demo=batch[IS_DEMO],
    )


def noise_prediction_of(fwd_out: dict[str, Any]) -> NoisePrediction:
    """The module's ``forward_train`` output as the losses' typed prediction."""
    return NoisePrediction(
        noise=fwd_out[NOISE],
        noise_pred=fwd_out[NOISE_PRED],
        noisy_actions=fwd_out[NOISY_ACTIONS],
        diffusion_t=fwd_out[DIFFUSION_T],
    )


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
            params, lr=config.lr, betas=(0.95, 0.999), weight_decay=config.dp.weight_decay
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
        windows = windows_of(batch)
        loss = diffusion_policy_loss(
            module,
            noise_prediction_of(fwd_out),
            windows,
            self.penalty,
            temperature=config.dp.aux_temperature,
        )
        self.metrics.log_value((module_id, DENOISE_LOSS_KEY), loss.denoising.detach(), window=1)
        if loss.off_reference is not None:
            self.metrics.log_value((module_id, AUX_LOSS_KEY), loss.off_reference.detach(), window=1)
        self.metrics.log_value(
            (module_id, WEIGHT_MEAN_KEY), windows.weights.mean().detach(), window=1
        )
        self.metrics.log_value(
            (module_id, DEMO_SHARE_KEY), windows.is_demo.mean().detach(), window=1
        )
        return loss.total

    @override(TorchLearner)
    def apply_gradients(self, gradients_dict: ParamDict) -> None:
        """The optimizer step, then the EMA step of every module."""
        super().apply_gradients(gradients_dict)
        for module_id, module in self.module.items():
            dp = module.unwrapped()
            if not isinstance(dp, DiffusionPolicyTorchRLModule):
                continue
            dp.ema_updates += 1
            decay = ema_decay(int(dp.ema_updates), power=self.config.dp.ema_power)
            update_ema(dp.ema_net, dp.noise_net, decay)
            self.metrics.log_value((module_id, EMA_DECAY_KEY), decay, window=1)
