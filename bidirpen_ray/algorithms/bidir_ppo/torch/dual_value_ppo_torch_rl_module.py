"""PPO RLModule with a shared trunk and two value heads, V_F and V_R (§III.C, Fig. 6).

``compute_values`` (what GAE bootstraps from, RLlib's ``ValueFunctionAPI``) returns the combined
critic ``V_C = α V_F + (1 − α) V_R``; ``compute_direction_values`` gives both heads, so the learner
can train each head on its own direction's episodes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
from ray.rllib.core.models.base import CRITIC, ENCODER_OUT
from ray.rllib.core.rl_module.apis.value_function_api import ValueFunctionAPI
from ray.rllib.utils.annotations import override
from torch import nn

from bidirpen_ray.algorithms.bidir_ppo.losses import combined_value
from bidirpen_ray.specs import settings_of

#: The one ``model_config`` key of this module: its :class:`DualValueSettings`.
DUAL_VALUE_SETTINGS_KEY = "bidirpen_dual_value"


@dataclass(frozen=True)
class DualValueSettings:
    """What the module reads of the experiment, resolved by the builder (no defaults here: the
    schema holds them).

    Attributes:
        alpha: α of V_C (``curriculum.alpha``; 1 where one reward critic serves, V_C = V_F).
        initial_log_std: ``algorithm.initial_log_std`` with ``auto`` resolved by the task's
            action space; ``None`` keeps RLlib's initialisation.
    """

    alpha: float
    initial_log_std: float | None


def dual_value_settings(model_config: Mapping[str, Any]) -> DualValueSettings:
    """The :class:`DualValueSettings` in a module's ``model_config``.

    Raises:
        SettingsError: There is none (the config was not built by this package's builders).
    """
    return settings_of(
        model_config,
        DUAL_VALUE_SETTINGS_KEY,
        DualValueSettings,
        owner="the dual-value PPO module",
        hint="they carry α of V_C (§III.C); build the config with "
        "bidirpen_ray.runtime.bridge.build_algorithm_config",
    )


class DualValuePPOTorchRLModule(DefaultPPOTorchRLModule):
    """Actor + V_F + V_R on one encoder; V_C = α V_F + (1 − α) V_R (α from ``model_config``)."""

    @override(DefaultPPOTorchRLModule)
    def setup(self) -> None:
        super().setup()
        settings = dual_value_settings(self.model_config)
        self.alpha = settings.alpha
        # V_F is the stock head (so inherited code that touches `self.vf` stays correct);
        # V_R is a second head of the same architecture. Both registered in a ModuleList.
        self.value_heads = nn.ModuleList(
            [self.vf, self.catalog.build_vf_head(framework=self.framework)]
        )
        if settings.initial_log_std is not None and hasattr(self.pi, "log_std"):
            # RLlib's free-log-std head starts at log σ = 0 (σ = 1, i.e. nearly uniform over a
            # [-1, 1] action box); a smaller σ keeps early episodes near the policy's mean.
            with torch.no_grad():
                self.pi.log_std.fill_(float(settings.initial_log_std))
                # The mean starts near 0 too (last layer × 0.01, zero bias: the actor init of
                # CleanRL's and ManiSkill's PPO baselines); RLlib's default init gives means
                # of |μ| ≈ 0.1–0.2, enough to knock a held cube out of the gripper.
                last = [m for m in self.pi.modules() if isinstance(m, nn.Linear)][-1]
                last.weight.mul_(0.01)
                if last.bias is not None:
                    last.bias.zero_()

    @override(DefaultPPOTorchRLModule)
    def get_non_inference_attributes(self) -> list[str]:
        return [*super().get_non_inference_attributes(), "value_heads"]

    def critic_embeddings(self, batch: dict[str, Any]) -> torch.Tensor:
        """The critic's encoder output for ``batch`` (shared or separate encoder)."""
        if hasattr(self.encoder, "critic_encoder"):
            return self.encoder.critic_encoder(batch)[ENCODER_OUT]
        return self.encoder(batch)[ENCODER_OUT][CRITIC]

    def compute_direction_values(
        self, batch: dict[str, Any], embeddings: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``[N, 2]``: V_F(s) in column ``FORWARD_HEAD``, V_R(s) in ``REVERSE_HEAD`` (see
        :mod:`~bidirpen_ray.algorithms.bidir_ppo.losses`)."""
        if embeddings is None:
            embeddings = self.critic_embeddings(batch)
        return torch.cat([head(embeddings) for head in self.value_heads], dim=-1)

    @override(ValueFunctionAPI)
    def compute_values(self, batch: dict[str, Any], embeddings: Any | None = None) -> torch.Tensor:
        return combined_value(self.compute_direction_values(batch, embeddings), self.alpha)
