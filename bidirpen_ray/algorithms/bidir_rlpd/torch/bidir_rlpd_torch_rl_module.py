"""RL module of RLPD (Ball et al. 2023, §VI.B): SAC's actor and a LayerNorm critic ensemble.

Forward passes (discrete actions, ``E`` = ``critic_ensemble_size``)::

    [obs]      -> [pi_encoder] -> [pi]                 -> action logits (inference/exploration)
    [obs]      -> [qf_ensemble[i]], i = 1..E           -> Q_i(s, ·)        [E, B, A]
    [next_obs] -> [target_qf_ensemble[i]], i = 1..E    -> Q'_i(s', ·)      [E, B, A] (no grad)

Each Q_i is ``Linear → LayerNorm → activation`` per hidden layer and a linear output with one value
per action (RLPD's critic: LayerNorm bounds the Q extrapolation on out-of-distribution actions,
Ball et al. 2023 §3.2). The members are separate ``nn.Module`` s in an ``nn.ModuleList``, so
their parameters are registered (optimizer, state dict, checkpoints, target sync). The EnvRunner
copy (``inference_only``) builds the actor only.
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
    QF_PREDS,
)
from ray.rllib.algorithms.sac.torch.default_sac_torch_rl_module import DefaultSACTorchRLModule
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.utils import make_target_network
from ray.rllib.core.models.base import ENCODER_OUT
from ray.rllib.core.rl_module.apis import InferenceOnlyAPI, QNetAPI, TargetNetworkAPI
from ray.rllib.core.rl_module.rl_module import RLModule
from ray.rllib.utils.annotations import override
from torch import nn

#: ``model_config`` keys (set from :class:`BidirRLPDConfig` via its model-config auto-includes).
ENSEMBLE_SIZE_KEY = "critic_ensemble_size"
LAYER_NORM_KEY = "critic_layer_norm"

#: ``forward_train`` outputs: every member's Q(s, ·) and target Q'(s', ·), ``[E, B, A]``.
QF_ENSEMBLE_PREDS = "qf_ensemble_preds"
QF_ENSEMBLE_TARGET_NEXT = "qf_ensemble_target_next"

#: Activations the critic MLP accepts (``model_config["fcnet_activation"]``).
ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "silu": nn.SiLU,
    "swish": nn.SiLU,
}


def critic_mlp(
    in_dim: int,
    hidden_sizes: list[int],
    out_dim: int,
    *,
    layer_norm: bool,
    activation: str = "relu",
) -> nn.Sequential:
    """One ensemble member: ``[Linear → LayerNorm? → act] × len(hidden) → Linear(out_dim)``.

    Raises:
        ValueError: unknown ``activation``.
    """
    if activation not in ACTIVATIONS:
        raise ValueError(
            f"unknown critic activation {activation!r}; allowed: {', '.join(ACTIVATIONS)}"
        )
    layers: list[nn.Module] = []
    width = in_dim
    for size in hidden_sizes:
        layers.append(nn.Linear(width, size))
        if layer_norm:
            layers.append(nn.LayerNorm(size))
        layers.append(ACTIVATIONS[activation]())
        width = size
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


def _log_probs(logits: torch.Tensor) -> torch.Tensor:
    # log π without softmax().log()'s −inf (and the NaN it makes in π·log π) for tiny π.
    return logits - torch.logsumexp(logits, dim=-1, keepdim=True)


class BidirRLPDTorchRLModule(DefaultSACTorchRLModule):
    """SAC actor (RLlib's catalog) + ``E`` LayerNorm Q-networks; discrete actions only.

    Raises:
        ValueError: a non-``Discrete`` action space (RLPD's demos exist for the grid maze only),
            or an ensemble size below 2.
    """

    @override(DefaultSACTorchRLModule)
    def setup(self) -> None:
        if not isinstance(self.action_space, gym.spaces.Discrete):
            raise ValueError(
                "BidirRLPD supports Discrete action spaces only (its demonstrations come from "
                f"the grid maze); got {type(self.action_space).__name__}"
            )
        if not (
            isinstance(self.observation_space, gym.spaces.Box) and self.observation_space.shape
        ):
            raise ValueError(
                f"BidirRLPD needs a flat Box observation space, got {self.observation_space}"
            )
        self.twin_q = False
        self.ensemble_size = int(self.model_config.get(ENSEMBLE_SIZE_KEY, 10))
        if self.ensemble_size < 2:
            raise ValueError(f"{ENSEMBLE_SIZE_KEY} must be >= 2, got {self.ensemble_size}")
        self.critic_layer_norm = bool(self.model_config.get(LAYER_NORM_KEY, True))
        self.pi_encoder = self.catalog.build_encoder(framework=self.framework)
        self.pi = self.catalog.build_pi_head(framework=self.framework)
        if not self.inference_only:
            hidden = [
                *self.model_config.get("fcnet_hiddens", [256, 256]),
                *self.model_config.get("head_fcnet_hiddens", []),
            ]
            obs_dim = int(torch.tensor(self.observation_space.shape).prod())
            self.qf_ensemble = nn.ModuleList(
                critic_mlp(
                    obs_dim,
                    hidden,
                    int(self.action_space.n),
                    layer_norm=self.critic_layer_norm,
                    activation=str(self.model_config.get("fcnet_activation", "relu")),
                )
                for _ in range(self.ensemble_size)
            )

    @override(TargetNetworkAPI)
    def make_target_networks(self) -> None:
        self.target_qf_ensemble = make_target_network(self.qf_ensemble)

    @override(InferenceOnlyAPI)
    def get_non_inference_attributes(self) -> list[str]:
        return ["qf_ensemble", "target_qf_ensemble"]

    @override(TargetNetworkAPI)
    def get_target_network_pairs(self) -> list[tuple[nn.Module, nn.Module]]:
        return [(self.qf_ensemble, self.target_qf_ensemble)]

    @override(RLModule)
    def _forward_train(self, batch: dict[str, Any]) -> dict[str, Any]:
        obs, next_obs = batch[Columns.OBS], batch[Columns.NEXT_OBS]
        logits = self.pi(self.pi_encoder({Columns.OBS: obs})[ENCODER_OUT])
        logits_next = self.pi(self.pi_encoder({Columns.OBS: next_obs})[ENCODER_OUT])
        log_probs, log_probs_next = _log_probs(logits), _log_probs(logits_next)
        q_all = self._ensemble(self.qf_ensemble, obs)
        with torch.no_grad():
            q_target_next = self._ensemble(self.target_qf_ensemble, next_obs)
        return {
            Columns.ACTION_DIST_INPUTS: logits,
            ACTION_PROBS: log_probs.exp(),
            ACTION_LOG_PROBS: log_probs,
            ACTION_PROBS_NEXT: log_probs_next.exp(),
            ACTION_LOG_PROBS_NEXT: log_probs_next,
            QF_ENSEMBLE_PREDS: q_all,
            QF_ENSEMBLE_TARGET_NEXT: q_target_next,
            # The actor's Q (ensemble mean, Ball et al. 2023); SAC's diagnostics read this key.
            QF_PREDS: q_all.mean(0),
        }

    @override(TargetNetworkAPI)
    def forward_target(self, batch: dict[str, Any], squeeze: bool = True) -> Any:
        """Every target member's Q'(s, ·), ``[E, B, A]`` (the learner takes a subset's min)."""
        return self._ensemble(self.target_qf_ensemble, batch[Columns.OBS])

    @override(QNetAPI)
    def compute_q_values(self, batch: dict[str, Any], squeeze: bool = True) -> Any:
        """Ensemble-mean Q(s, ·), ``[B, A]``."""
        return self._ensemble(self.qf_ensemble, batch[Columns.OBS]).mean(0)

    @staticmethod
    def _ensemble(members: nn.ModuleList, obs: torch.Tensor) -> torch.Tensor:
        flat = obs.reshape(obs.shape[0], -1).float()
        return torch.stack([member(flat) for member in members])
