"""RL module of Diffusion Policy (Chi et al. 2023; §VI.C): noise net, EMA copy, chunked execution.

* ``noise_net``: :class:`~bidirpen_ray.algorithms.diffusion_policy.unet1d.ConditionalUnet1D`,
  ε̂(x_t, t | observation history), trained by the learner (:meth:`_forward_train` draws t and ε
  and predicts the noise of the batch's chunks).
* ``ema_net``: the exponential moving average of ``noise_net``'s weights (the learner updates it
  after every optimizer step); every action comes from it, as in Chi et al.
* Normalisation: observations and actions are mapped to [−1, 1] per dimension with the demos'
  min / max (Chi et al.'s "limits" normaliser; dimensions that never change map to 0). The
  limits are buffers of the module, set from the demos when the algorithm starts and carried by
  weight syncs and checkpoints.
* Chunked execution: the module is stateful. Its state per env is the observation history
  ``[T_o, D]``, the queue of actions still to execute ``[T_a, A]`` and how many remain; RLlib's
  EnvRunner hands it back every step and starts each episode from :meth:`get_initial_state`, so a
  new episode starts with an empty queue and a history filled with its first observation. When
  the queue is empty the module samples a chunk of T_p actions by DDIM from the EMA net and
  queues ``chunk[T_o − 1 : T_o − 1 + T_a]``.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.torch.torch_rl_module import TorchRLModule
from ray.rllib.utils.annotations import override
from torch import nn

from bidirpen_ray.algorithms.diffusion_policy.noise_schedule import NoiseSchedule
from bidirpen_ray.algorithms.diffusion_policy.unet1d import ConditionalUnet1D
from bidirpen_ray.algorithms.diffusion_policy.windows import Horizons
from bidirpen_ray.config.schema import DiffusionPolicySettings
from bidirpen_ray.specs import settings_of

#: ``model_config`` key of ``algorithm.dp`` (a :class:`~bidirpen_ray.config.schema.
#: DiffusionPolicySettings`, whole; put there by :class:`~bidirpen_ray.algorithms.
#: diffusion_policy.diffusion_policy.DiffusionPolicyConfig`).
DP_SETTINGS_KEY = "dp_settings"
#: ``model_config`` key of the experiment's seed (RLlib's ``seed``; ``None``: 0), which seeds the
#: module's own DDIM sampler.
SEED_KEY = "seed"

#: The module's state (chunked execution).
OBS_HISTORY = "obs_history"
ACTION_QUEUE = "action_queue"
QUEUED = "queued"

#: ``forward_train`` outputs.
NOISE = "noise"
NOISE_PRED = "noise_pred"
NOISY_ACTIONS = "noisy_actions"
DIFFUSION_T = "diffusion_t"

#: Normalised action chunks live in [−CLIP, CLIP]; DDIM clips x̂_0 to it.
CLIP = 1.0


def to_unit_box(x: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """``[low, high] → [−1, 1]`` per dimension; a constant dimension (high = low) maps to 0."""
    span = high - low
    safe = torch.where(span > 0, span, torch.ones_like(span))
    return torch.where(span > 0, 2 * (x - low) / safe - 1, torch.zeros_like(x))


def from_unit_box(x: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`to_unit_box` (a constant dimension gets its constant)."""
    return low + (x + 1) / 2 * (high - low)


def dp_settings_in(model_config: Mapping[str, Any]) -> DiffusionPolicySettings:
    """``algorithm.dp`` from a module's ``model_config``; a clear error where it is missing."""
    return settings_of(
        model_config,
        DP_SETTINGS_KEY,
        DiffusionPolicySettings,
        owner="the Diffusion Policy module",
        hint="it is algorithm.dp, which DiffusionPolicyConfig puts there; build the config with "
        "diffusion_policy_config",
    )


class DiffusionPolicyTorchRLModule(TorchRLModule):
    """Chi et al.'s Diffusion Policy as a stateful RLlib module (see the module docstring)."""

    @override(TorchRLModule)
    def setup(self) -> None:
        settings = dp_settings_in(self.model_config)
        self.horizons = Horizons.of(settings)
        self.num_inference_steps = settings.num_inference_steps
        self.obs_dim = int(np.prod(self.observation_space.shape))
        self.action_dim = int(np.prod(self.action_space.shape))
        self.schedule = NoiseSchedule(settings.num_diffusion_steps)
        self.noise_net = ConditionalUnet1D(
            self.action_dim,
            self.horizons.obs * self.obs_dim,
            down_dims=tuple(settings.down_dims),
            step_embed_dim=settings.step_embed_dim,
            kernel_size=settings.kernel_size,
            n_groups=settings.n_groups,
        )
        self.ema_net = copy.deepcopy(self.noise_net)
        self.ema_net.requires_grad_(False)
        low = torch.as_tensor(self.action_space.low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(self.action_space.high, dtype=torch.float32).reshape(-1)
        # Until set from the demos: the action box, and observations taken as they are.
        self.register_buffer("action_low", low.clone())
        self.register_buffer("action_high", high.clone())
        self.register_buffer("obs_low", -torch.ones(self.obs_dim))
        self.register_buffer("obs_high", torch.ones(self.obs_dim))
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))
        self._sampler = torch.Generator().manual_seed(int(self.model_config[SEED_KEY] or 0))

    def set_normalizer(
        self,
        obs_low: np.ndarray,
        obs_high: np.ndarray,
        action_low: np.ndarray,
        action_high: np.ndarray,
    ) -> None:
        """Set the [−1, 1] maps from the demos' per-dimension limits."""
        for name, value in (
            ("obs_low", obs_low),
            ("obs_high", obs_high),
            ("action_low", action_low),
            ("action_high", action_high),
        ):
            getattr(self, name).copy_(torch.as_tensor(value, dtype=torch.float32).reshape(-1))

    # -- training -----------------------------------------------------------------------------
    def normalized_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """``[B, T_o, D]`` → normalised and flattened ``[B, T_o · D]`` (the condition)."""
        return to_unit_box(obs, self.obs_low, self.obs_high).reshape(obs.shape[0], -1)

    def normalized_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return to_unit_box(actions, self.action_low, self.action_high)

    def denormalized_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return from_unit_box(actions, self.action_low, self.action_high)

    @override(TorchRLModule)
    def _forward_train(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        """Noise prediction on the batch's chunks: t ~ U{0, T−1}, ε ~ N(0, I), x_t ~ Q(x_t|x_0)."""
        x0 = self.normalized_actions(batch[Columns.ACTIONS])
        cond = self.normalized_obs(batch[Columns.OBS])
        t = torch.randint(0, self.schedule.num_steps, (x0.shape[0],), device=x0.device)
        noise = torch.randn_like(x0)
        x_t = self.schedule.add_noise(x0, noise, t)
        return {
            NOISE: noise,
            NOISE_PRED: self.noise_net(x_t, t, cond),
            NOISY_ACTIONS: x_t,
            DIFFUSION_T: t,
        }

    # -- acting -------------------------------------------------------------------------------
    @override(TorchRLModule)
    def is_stateful(self) -> bool:
        return True

    @override(TorchRLModule)
    def get_initial_state(self) -> dict[str, torch.Tensor]:
        return {
            OBS_HISTORY: torch.zeros(self.horizons.obs, self.obs_dim),
            ACTION_QUEUE: torch.zeros(self.horizons.action, self.action_dim),
            # −1: the episode has not taken a step yet (the history is filled on the first one).
            QUEUED: torch.full((), -1.0),
        }

    @torch.no_grad()
    def sample_chunks(self, obs_history: torch.Tensor) -> torch.Tensor:
        """T_p actions per row by DDIM from the EMA net, in the env's action units.

        DDIM keeps x̂_0 in [−1, 1], which maps onto the demos' action limits, and those lie in
        the action box (the demo conversion checks it); the final clamp only catches rounding
        at the limits."""
        cond = self.normalized_obs(obs_history)
        chunk = self.schedule.ddim_sample(
            lambda x, t: self.ema_net(x, t, cond),
            (obs_history.shape[0], self.horizons.prediction, self.action_dim),
            self.num_inference_steps,
            generator=self._sampler,
            clip=CLIP,
        )
        actions = self.denormalized_actions(chunk)
        return torch.maximum(torch.minimum(actions, self.action_high), self.action_low)

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, state: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One step of chunked execution for a batch of envs: ``[B, D]`` obs and their state."""
        history = state[OBS_HISTORY].to(obs.dtype)
        queue = state[ACTION_QUEUE].to(obs.dtype)
        queued = state[QUEUED].reshape(-1).to(torch.long)
        fresh = queued < 0
        shifted = torch.cat([history[:, 1:], obs[:, None]], dim=1)
        first = obs[:, None].expand(-1, self.horizons.obs, -1)
        history = torch.where(fresh[:, None, None], first, shifted)
        empty = queued <= 0
        if bool(empty.any()):
            rows = torch.nonzero(empty).reshape(-1)
            start = self.horizons.obs - 1
            chunk = self.sample_chunks(history[rows])
            queue = queue.clone()
            queue[rows] = chunk[:, start : start + self.horizons.action]
            queued = queued.clone()
            queued[rows] = self.horizons.action
        index = self.horizons.action - queued
        action = queue[torch.arange(len(obs)), index]
        new_state = {OBS_HISTORY: history, ACTION_QUEUE: queue, QUEUED: (queued - 1).float()}
        return action, new_state

    def _act_on_batch(self, batch: dict[str, Any]) -> dict[str, Any]:
        obs = batch[Columns.OBS]
        timed = obs.dim() == 3  # RLlib adds a time rank for stateful modules
        flat = obs[:, -1] if timed else obs
        action, state = self.act(flat.float(), batch[Columns.STATE_IN])
        return {
            Columns.ACTIONS: action[:, None] if timed else action,
            Columns.STATE_OUT: state,
        }

    @override(TorchRLModule)
    def _forward_inference(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._act_on_batch(batch)

    @override(TorchRLModule)
    def _forward_exploration(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        # DP explores by its own sampling noise (the initial x_T of every chunk).
        return self._act_on_batch(batch)

    @override(TorchRLModule)
    def _forward(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._act_on_batch(batch)


def ema_decay(step: int, power: float, max_decay: float = 0.9999) -> float:
    """Chi et al.'s EMA warm-up: ``min(1 − (1 + step) ** −power, max_decay)``, 0 at step 0
    (``power``: ``algorithm.dp.ema_power``)."""
    if step <= 0:
        return 0.0
    return float(min(1.0 - (1.0 + step) ** -power, max_decay))


@torch.no_grad()
def update_ema(ema: nn.Module, online: nn.Module, decay: float) -> None:
    """``θ_ema ← decay · θ_ema + (1 − decay) · θ`` for every parameter and buffer."""
    ema_params: list[torch.Tensor] = list(ema.parameters())
    online_params: list[torch.Tensor] = [p.detach() for p in online.parameters()]
    torch._foreach_lerp_(ema_params, online_params, 1.0 - decay)
    for e, o in zip(ema.buffers(), online.buffers(), strict=True):
        e.copy_(o)
