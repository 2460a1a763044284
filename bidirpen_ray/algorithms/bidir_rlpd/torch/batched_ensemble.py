"""E critics as one batched network: stacked weights, one batched matmul per layer (§VI.B).

RLPD's critic is an ensemble of E LayerNorm MLPs (Ball et al. 2023 §3.2; RFCL uses the same for
ManiSkill). Running E ``nn.Sequential`` members in a Python loop costs E small matmuls, E
LayerNorms and E activations per layer, forward and backward; here every layer is one
``torch.baddbmm`` over weights ``[E, in, out]`` and one ``layer_norm`` over ``[E, B, out]``, so the
ensemble costs about what one network of E× the width costs (``scripts/bench_sac_update.py``
measures both forms). ``torch.func.stack_module_state`` + ``vmap`` would do the same through
functorch; stacked parameters are written out here because they stay ordinary ``nn.Parameter`` s
(optimizers, state dicts, RLlib's target-network sync and weight broadcast need nothing special)
and the forward is four lines.

Each member is initialised independently as ``nn.Linear`` / ``nn.LayerNorm`` would be, so the
ensemble starts as E different networks (their disagreement is what the subset-min target uses).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (torch's own convention)

#: Activations the critic accepts (``model_config["fcnet_activation"]``).
ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "relu": F.relu,
    "tanh": torch.tanh,
    "elu": F.elu,
    "silu": F.silu,
    "swish": F.silu,
}


class BatchedEnsembleMLP(nn.Module):
    """``E`` MLPs ``[Linear → LayerNorm? → act] × len(hidden) → Linear(out)`` in one module.

    Args:
        ensemble_size: E ≥ 1.
        in_dim: Input width (obs, or obs ‖ action for continuous Q).
        hidden_sizes: Hidden widths.
        out_dim: Output width (|A| for discrete Q(s, ·), 1 for continuous Q(s, a)).
        layer_norm: LayerNorm (with its affine scale and shift, per member) after each hidden
            linear layer.
        activation: One of :data:`ACTIVATIONS`.

    Raises:
        ValueError: ``ensemble_size`` < 1, an empty width, or an unknown activation.
    """

    def __init__(
        self,
        ensemble_size: int,
        in_dim: int,
        hidden_sizes: list[int],
        out_dim: int,
        *,
        layer_norm: bool,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        if ensemble_size < 1:
            raise ValueError(f"ensemble_size must be >= 1, got {ensemble_size}")
        if activation not in ACTIVATIONS:
            raise ValueError(
                f"unknown critic activation {activation!r}; allowed: {', '.join(ACTIVATIONS)}"
            )
        widths = [in_dim, *hidden_sizes, out_dim]
        if min(widths) < 1:
            raise ValueError(f"every layer width must be >= 1, got {widths}")
        self.ensemble_size = ensemble_size
        self.layer_norm = layer_norm
        self.activation_name = activation
        self._act: Callable[[torch.Tensor], torch.Tensor] = ACTIVATIONS[activation]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.norm_weights = nn.ParameterList()
        self.norm_biases = nn.ParameterList()
        for i, (fan_in, fan_out) in enumerate(itertools.pairwise(widths)):
            # nn.Linear's default init (kaiming_uniform with a = √5 → U(±1/√fan_in)), per member.
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(
                nn.Parameter(torch.empty(ensemble_size, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(
                nn.Parameter(torch.empty(ensemble_size, 1, fan_out).uniform_(-bound, bound))
            )
            if layer_norm and i < len(hidden_sizes):
                self.norm_weights.append(nn.Parameter(torch.ones(ensemble_size, 1, fan_out)))
                self.norm_biases.append(nn.Parameter(torch.zeros(ensemble_size, 1, fan_out)))

    def forward(self, x: torch.Tensor, *, detach_params: bool = False) -> torch.Tensor:
        """Every member's output.

        Args:
            x: ``[B, in]`` (the same input for all members) or ``[E, B, in]``.
            detach_params: Use the parameters without gradient (the actor's loss reads Q(s, ã)
                and must move ã, not the critics).

        Returns:
            ``[E, B, out]``.
        """
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.ensemble_size, -1, -1)
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            if detach_params:
                weight, bias = weight.detach(), bias.detach()
            x = torch.baddbmm(bias, x, weight)
            if i == last:
                break
            if self.layer_norm:
                scale, shift = self.norm_weights[i], self.norm_biases[i]
                if detach_params:
                    scale, shift = scale.detach(), shift.detach()
                x = torch.addcmul(shift, F.layer_norm(x, x.shape[-1:]), scale)
            x = self._act(x)
        return x

    def member_state(self, member: int) -> dict[str, torch.Tensor]:
        """Member ``member``'s parameters as an ``nn.Sequential`` of ``nn.Linear`` /
        ``nn.LayerNorm`` would name them (``0.weight`` is ``[out, in]``) -- for tests and for
        reading one member with ordinary torch modules."""
        state: dict[str, torch.Tensor] = {}
        index = 0
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            state[f"{index}.weight"] = weight[member].detach().T.clone()
            state[f"{index}.bias"] = bias[member, 0].detach().clone()
            index += 1
            if i == last:
                break
            if self.layer_norm:
                state[f"{index}.weight"] = self.norm_weights[i][member, 0].detach().clone()
                state[f"{index}.bias"] = self.norm_biases[i][member, 0].detach().clone()
                index += 1
            index += 1  # the activation
        return state
