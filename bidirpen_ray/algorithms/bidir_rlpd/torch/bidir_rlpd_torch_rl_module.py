"""RL module of RLPD (Ball et al. 2023, §VI.B): SAC's actor and a batched LayerNorm critic ensemble.

Forward passes (``E`` = ``algorithm.rlpd.critic_ensemble_size``, one batched network for all
members, :class:`~bidirpen_ray.algorithms.bidir_rlpd.torch.batched_ensemble.BatchedEnsembleMLP`)::

    discrete actions (grid maze):
    [obs]        -> [pi_encoder] -> [pi]            -> action logits
    [obs]        -> [qf_ensemble]                   -> Q_i(s, ·)          [E, B, A]
    [next_obs]   -> [target_qf_ensemble]            -> Q'_i(s', ·)        [E, B, A] (no grad)

    continuous (Box) actions (ManiSkill):
    [obs]        -> [pi_encoder] -> [pi]            -> (μ, log σ) of a tanh-squashed Gaussian
    [obs ‖ a]    -> [qf_ensemble]                   -> Q_i(s, a)          [E, B]
    [s' ‖ a'∼π]  -> [target_qf_ensemble]            -> Q'_i(s', a')       [E, B] (no grad)

The actor is RLlib's SAC catalog (``fcnet_hiddens``, RLlib's ``TorchSquashedGaussian`` with log σ
clipped as RLlib clips it). Each Q_i is ``Linear → LayerNorm → activation`` per hidden layer and a
linear output (RLPD's critic: LayerNorm bounds the Q extrapolation on out-of-distribution
actions, Ball et al. 2023 §3.2). The actor's Q(s, ã) for the policy loss is
:meth:`BidirRLPDTorchRLModule.q_for_actor` (critic parameters detached), called by the learner
only on the steps that update the actor. The EnvRunner copy (``inference_only``) builds the actor
only.
"""

from __future__ import annotations

from collections.abc import Mapping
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

from bidirpen_ray.algorithms.bidir_rlpd.torch.batched_ensemble import BatchedEnsembleMLP
from bidirpen_ray.config.schema import RLPDConfig
from bidirpen_ray.specs import settings_of

#: ``model_config`` key of the run's RLPD settings (``exp.algorithm.rlpd``, set from
#: :class:`~bidirpen_ray.algorithms.bidir_rlpd.BidirRLPDConfig` via its model-config
#: auto-includes); read back with :func:`rlpd_settings_from`.
RLPD_SETTINGS_KEY = "bidirpen_rlpd_settings"

#: ``forward_train`` outputs: every member's Q and target Q' (``[E, B, A]`` discrete,
#: ``[E, B]`` continuous).
QF_ENSEMBLE_PREDS = "qf_ensemble_preds"
QF_ENSEMBLE_TARGET_NEXT = "qf_ensemble_target_next"
#: ``forward_train`` output (continuous): log π(a'|s') of the next action the target used.
LOGP_NEXT = "logp_next_resampled"


def rlpd_settings_from(model_config: Mapping[str, Any]) -> RLPDConfig:
    """The :class:`~bidirpen_ray.config.schema.RLPDConfig` in an RL module's ``model_config``.

    Raises:
        SettingsError: ``model_config`` holds none (the module was not built from a
            ``BidirRLPDConfig`` with ``rlpd_settings``).
    """
    return settings_of(
        model_config,
        RLPD_SETTINGS_KEY,
        RLPDConfig,
        owner="the RLPD module",
        hint="it is the experiment's algorithm.rlpd; build the module from a BidirRLPDConfig "
        "with rlpd_settings (bidirpen_ray.algorithms.bidir_rlpd.builder)",
    )


def _log_probs(logits: torch.Tensor) -> torch.Tensor:
    # log π without softmax().log()'s −inf (and the NaN it makes in π·log π) for tiny π.
    return logits - torch.logsumexp(logits, dim=-1, keepdim=True)


def _flat(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(x.shape[0], -1).float()


class BidirRLPDTorchRLModule(DefaultSACTorchRLModule):
    """SAC actor (RLlib's catalog) + an ``E``-member batched LayerNorm Q ensemble.

    Its settings are the experiment's ``algorithm.rlpd`` (:func:`rlpd_settings_from`): the
    ensemble size, ``layer_norm`` and ``critic_hidden_sizes`` (None: the actor's widths).

    Raises:
        ValueError: an action space that is neither ``Discrete`` nor a 1-D ``Box``, a non-flat
            observation space, or no RLPD settings in ``model_config``.
    """

    @override(DefaultSACTorchRLModule)
    def setup(self) -> None:
        self.discrete = isinstance(self.action_space, gym.spaces.Discrete)
        if not self.discrete and not (
            isinstance(self.action_space, gym.spaces.Box) and len(self.action_space.shape) == 1
        ):
            raise ValueError(
                f"BidirRLPD supports Discrete or 1-D Box action spaces, got {self.action_space}"
            )
        if not (
            isinstance(self.observation_space, gym.spaces.Box) and self.observation_space.shape
        ):
            raise ValueError(
                f"BidirRLPD needs a flat Box observation space, got {self.observation_space}"
            )
        self.twin_q = False
        self.settings = rlpd_settings_from(self.model_config)
        self.pi_encoder = self.catalog.build_encoder(framework=self.framework)
        self.pi = self.catalog.build_pi_head(framework=self.framework)
        if not self.inference_only:
            hidden = self.settings.critic_hidden_sizes or [
                *self.model_config.get("fcnet_hiddens", [256, 256]),
                *self.model_config.get("head_fcnet_hiddens", []),
            ]
            obs_dim = int(torch.tensor(self.observation_space.shape).prod())
            if self.discrete:
                in_dim, out_dim = obs_dim, int(self.action_space.n)
            else:
                in_dim, out_dim = obs_dim + int(self.action_space.shape[0]), 1
            self.qf_ensemble = BatchedEnsembleMLP(
                self.settings.critic_ensemble_size,
                in_dim,
                list(hidden),
                out_dim,
                layer_norm=self.settings.layer_norm,
                activation=str(self.model_config.get("fcnet_activation", "relu")),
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

    def action_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """The actor's distribution inputs for ``obs``."""
        return self.pi(self.pi_encoder({Columns.OBS: obs})[ENCODER_OUT])

    @override(RLModule)
    def _forward_train(self, batch: dict[str, Any]) -> dict[str, Any]:
        obs, next_obs = batch[Columns.OBS], batch[Columns.NEXT_OBS]
        logits = self.action_logits(obs)
        if self.discrete:
            return self._forward_train_discrete(obs, next_obs, logits)
        out: dict[str, Any] = {Columns.ACTION_DIST_INPUTS: logits}
        q_all = self.qf_ensemble(torch.cat([_flat(obs), _flat(batch[Columns.ACTIONS])], -1))
        with torch.no_grad():
            dist_next = self.get_train_action_dist_cls().from_logits(self.action_logits(next_obs))
            actions_next, logp_next = dist_next.sample_and_logp()
            q_target_next = self.target_qf_ensemble(torch.cat([_flat(next_obs), actions_next], -1))
        out[QF_ENSEMBLE_PREDS] = q_all.squeeze(-1)
        out[QF_ENSEMBLE_TARGET_NEXT] = q_target_next.squeeze(-1)
        out[LOGP_NEXT] = logp_next
        out[QF_PREDS] = out[QF_ENSEMBLE_PREDS].mean(0)
        return out

    def _forward_train_discrete(
        self, obs: torch.Tensor, next_obs: torch.Tensor, logits: torch.Tensor
    ) -> dict[str, Any]:
        logits_next = self.action_logits(next_obs)
        log_probs, log_probs_next = _log_probs(logits), _log_probs(logits_next)
        q_all = self.qf_ensemble(_flat(obs))
        with torch.no_grad():
            q_target_next = self.target_qf_ensemble(_flat(next_obs))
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

    def q_for_actor(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q_i(s, ã) of every member with the critic parameters detached, ``[E, B]``: the
        gradient of the policy loss reaches ã (and so the actor), never the critics."""
        return self.qf_ensemble(torch.cat([_flat(obs), actions], -1), detach_params=True).squeeze(
            -1
        )

    @override(TargetNetworkAPI)
    def forward_target(self, batch: dict[str, Any], squeeze: bool = True) -> Any:
        """Every target member's Q' (``[E, B, A]`` discrete, ``[E, B]`` for ``obs ‖ actions``)."""
        return self._ensemble_on(self.target_qf_ensemble, batch)

    @override(QNetAPI)
    def compute_q_values(self, batch: dict[str, Any], squeeze: bool = True) -> Any:
        """Ensemble-mean Q (``[B, A]`` discrete, ``[B]`` continuous)."""
        return self._ensemble_on(self.qf_ensemble, batch).mean(0)

    def _ensemble_on(self, members: BatchedEnsembleMLP, batch: dict[str, Any]) -> torch.Tensor:
        if self.discrete:
            return members(_flat(batch[Columns.OBS]))
        x = torch.cat([_flat(batch[Columns.OBS]), _flat(batch[Columns.ACTIONS])], -1)
        return members(x).squeeze(-1)
