"""PPO RLModule with a shared trunk and two value heads, V_F and V_R (§III.C, Fig. 6).

``compute_values`` (what GAE bootstraps from, RLlib's ``ValueFunctionAPI``) returns the combined
critic ``V_C = α V_F + (1 − α) V_R``; ``compute_direction_values`` gives both heads, so the learner
can train each head on its own direction's episodes.
"""

from __future__ import annotations

from typing import Any

import torch
from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
from ray.rllib.core.models.base import CRITIC, ENCODER_OUT
from ray.rllib.core.rl_module.apis.value_function_api import ValueFunctionAPI
from ray.rllib.utils.annotations import override
from torch import nn

#: ``model_config`` key of α, the forward head's weight in V_C.
ALPHA_KEY = "bidirpen_alpha"
#: ``model_config`` key of the initial log std of a free (state-independent) Gaussian policy.
INITIAL_LOG_STD_KEY = "bidirpen_initial_log_std"
#: Index of each head in ``value_heads``.
FORWARD_HEAD, REVERSE_HEAD = 0, 1


class DualValuePPOTorchRLModule(DefaultPPOTorchRLModule):
    """Actor + V_F + V_R on one encoder; V_C = α V_F + (1 − α) V_R (α from ``model_config``)."""

    @override(DefaultPPOTorchRLModule)
    def setup(self) -> None:
        super().setup()
        if ALPHA_KEY not in self.model_config:
            # α's default and range live in the schema (curriculum.alpha) only.
            raise ValueError(
                f"model_config lacks {ALPHA_KEY!r} (α of V_C, §III.C); build the config with "
                "bidirpen_ray.runtime.bridge.build_algorithm_config"
            )
        self.alpha = float(self.model_config[ALPHA_KEY])
        # V_F is the stock head (so inherited code that touches `self.vf` stays correct);
        # V_R is a second head of the same architecture. Both registered in a ModuleList.
        self.value_heads = nn.ModuleList(
            [self.vf, self.catalog.build_vf_head(framework=self.framework)]
        )
        initial_log_std = self.model_config.get(INITIAL_LOG_STD_KEY)
        if initial_log_std is not None and hasattr(self.pi, "log_std"):
            # RLlib's free-log-std head starts at log σ = 0 (σ = 1, i.e. nearly uniform over a
            # [-1, 1] action box); a smaller σ keeps early episodes near the policy's mean.
            with torch.no_grad():
                self.pi.log_std.fill_(float(initial_log_std))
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
        """``[N, 2]``: column 0 is V_F(s), column 1 is V_R(s)."""
        if embeddings is None:
            embeddings = self.critic_embeddings(batch)
        return torch.cat([head(embeddings) for head in self.value_heads], dim=-1)

    @override(ValueFunctionAPI)
    def compute_values(self, batch: dict[str, Any], embeddings: Any | None = None) -> torch.Tensor:
        values = self.compute_direction_values(batch, embeddings)
        return (
            self.alpha * values[..., FORWARD_HEAD] + (1.0 - self.alpha) * values[..., REVERSE_HEAD]
        )
