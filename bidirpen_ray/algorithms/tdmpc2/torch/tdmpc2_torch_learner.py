"""Learner of TD-MPC2 (Hansen et al. 2024; §VI.D; docs/method.md, "TD-MPC2").

A thin adapter: a batch is ``B`` replayed sub-trajectories, batch first (RLlib splits and moves
batches along their first axis): ``obs [B, H + 1, D]``, ``actions [B, H, A]`` (the [−1, 1] box),
``rewards [B, H]`` (already the shaped r' = r − ρ·p_t), ``terminated [B, H]`` and
``direction [B]``. :func:`sub_trajectories_of` turns it into the losses' time-first
:class:`~bidirpen_ray.algorithms.tdmpc2.losses.SubTrajectories`, and
:mod:`~bidirpen_ray.algorithms.tdmpc2.losses` computes the world model's consistency / reward /
value terms plus the policy prior's term on the detached latent rollout (weights: ``algorithm.
tdmpc2``, γ: ``algorithm.gamma``); the parts go to RLlib's metrics. The two losses touch
disjoint parameters, so one backward pass gives each optimizer its own gradient:

* ``encoder``: the encoder, at ``lr · enc_lr_scale`` (Hansen et al.: 0.3);
* ``model``: dynamics, reward head and Q heads, at ``lr``;
* ``policy``: the policy prior, at ``lr`` (Adam ε = 1e-5, as Hansen et al.).

Gradients are clipped per optimizer (RLlib's ``grad_clip``, global norm; Hansen et al.: 20), and
after every step the target Q heads move by ``algorithm.tdmpc2.tau``
(:meth:`TDMPC2TorchLearner.after_gradient_based_update`).
"""

from __future__ import annotations

from typing import Any

import torch
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import ModuleID, TensorType

from bidirpen_ray.algorithms.tdmpc2.losses import (
    LossCoefficients,
    RunningScale,
    SubTrajectories,
    policy_prior_loss,
    world_model_loss,
)
from bidirpen_ray.algorithms.tdmpc2.torch.tdmpc2_torch_rl_module import TDMPC2TorchRLModule

#: Batch columns.
OBS, ACTIONS, REWARDS, TERMINATED, DIRECTION = (
    "obs",
    "actions",
    "rewards",
    "terminated",
    "direction",
)

#: Learner metrics (per module).
CONSISTENCY_LOSS_KEY = "consistency_loss"
REWARD_LOSS_KEY = "reward_loss"
VALUE_LOSS_KEY = "value_loss"
POLICY_LOSS_KEY = "policy_loss"
Q_SCALE_KEY = "q_scale"


def sub_trajectories_of(batch: dict[str, Any], num_directions: int) -> SubTrajectories:
    """The RLlib batch (batch first) as the losses' time-first sub-trajectories; the direction
    only with two directions of Q heads."""
    return SubTrajectories(
        obs=batch[OBS].float().transpose(0, 1),
        actions=batch[ACTIONS].float().transpose(0, 1),
        rewards=batch[REWARDS].float().transpose(0, 1)[..., None],
        terminated=batch[TERMINATED].float().transpose(0, 1)[..., None],
        direction=batch[DIRECTION].long() if num_directions > 1 else None,
    )


class TDMPC2TorchLearner(TorchLearner):
    """TD-MPC2's losses, three optimizers and the target EMA (see the module docstring)."""

    @override(TorchLearner)
    def build(self) -> None:
        super().build()
        self.scales: dict[ModuleID, RunningScale] = {}

    @override(TorchLearner)
    def configure_optimizers_for_module(self, module_id: ModuleID, config: Any = None) -> None:
        model = self._module[module_id].unwrapped().world_model
        encoder = list(model.encoder.parameters())
        policy = list(model.policy.parameters())
        mine = {id(p) for p in encoder + policy}
        rest = [p for p in model.parameters() if p.requires_grad and id(p) not in mine]
        encoder_lr = config.lr * config.tdmpc2.enc_lr_scale
        for name, params, lr, eps in (
            ("encoder", encoder, encoder_lr, 1e-8),
            ("model", rest, config.lr, 1e-8),
            ("policy", policy, config.lr, 1e-5),
        ):
            self.register_optimizer(
                module_id=module_id,
                optimizer_name=name,
                optimizer=torch.optim.Adam(params, lr=lr, eps=eps),
                params=params,
                lr_or_lr_schedule=lr,
            )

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
        assert isinstance(module, TDMPC2TorchRLModule)
        model = module.world_model
        settings = config.tdmpc2
        coefficients = LossCoefficients.of(settings, discount=config.gamma)
        windows = sub_trajectories_of(batch, model.sizes.num_directions)
        loss = world_model_loss(model, windows, coefficients)
        scale = self.scales.setdefault(module_id, RunningScale(settings.tau))
        pi_loss = policy_prior_loss(model, loss.latents, scale, coefficients, module.alpha)
        for key, value in (
            (CONSISTENCY_LOSS_KEY, loss.consistency),
            (REWARD_LOSS_KEY, loss.reward),
            (VALUE_LOSS_KEY, loss.value),
            (POLICY_LOSS_KEY, pi_loss),
        ):
            self.metrics.log_value((module_id, key), value.detach(), window=1)
        self.metrics.log_value((module_id, Q_SCALE_KEY), float(scale.value), window=1)
        return loss.total + pi_loss

    @override(TorchLearner)
    def after_gradient_based_update(self, *, timesteps: dict[str, Any]) -> None:
        """RLlib's bookkeeping, then the target Q heads' EMA step (τ)."""
        super().after_gradient_based_update(timesteps=timesteps)
        for module_id, module in self.module.items():
            tdmpc2 = module.unwrapped()
            if isinstance(tdmpc2, TDMPC2TorchRLModule):
                tdmpc2.world_model.soft_update_target(
                    self.config.get_config_for_module(module_id).tdmpc2.tau
                )
