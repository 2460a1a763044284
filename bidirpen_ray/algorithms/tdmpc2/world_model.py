"""TD-MPC2's implicit world model (Hansen et al. 2024; paper §VI.D). Ray-free.

Five parts, all MLPs of ``Linear → LayerNorm → Mish`` layers as in Hansen et al. (SiLU by
default here, :func:`make_activation` says why):

* encoder ``h(s) → z``, ending in **SimNorm** (the latent split into groups of ``simnorm_dim``,
  a softmax over each group: a product of simplices, which keeps the latent bounded);
* latent dynamics ``d(z, a) → z'``, also ending in SimNorm;
* reward head ``R(z, a)`` and a **Q ensemble** ``Q_i(z, a)`` (``num_q`` = 5 heads, dropout on the
  first layer), both predicting logits over two-hot bins (:mod:`.twohot`), last layers zeroed;
* policy prior ``π(z)``: a tanh-squashed Gaussian whose log-std is squashed into
  ``[log_std_min, log_std_max]``.

Targets bootstrap from an EMA copy of the Q ensemble (:meth:`WorldModel.soft_update_target`);
``reduce="min"`` takes the smaller of two heads drawn at random (Hansen et al.'s ``min``),
``"avg"`` their mean.

Bidirectional learning (docs/method.md, "TD-MPC2", as §III.C does for PPO): with
``num_directions = 2`` there are ``num_q`` Q heads per direction (forward, reverse), each trained
on its own direction's episodes, and whatever acts (planning, the policy prior's loss) uses the
mix ``Q_C = α Q_F + (1 − α) Q_R`` (:meth:`WorldModel.q_value`).

The ensemble runs as one batched network (stacked weights and ``torch.baddbmm``), not a Python
loop over heads; written here rather than with ``torch.func.stack_module_state`` so that the
stacked weights stay ordinary parameters an optimiser and a state dict see directly.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import nn
from torch.nn import functional

from bidirpen_ray.algorithms.tdmpc2.twohot import TwoHot

if TYPE_CHECKING:
    from bidirpen_ray.config.schema import TDMPC2Settings

#: Index of each direction's Q heads (as the PPO module's value heads).
FORWARD, REVERSE = 0, 1


@dataclass(frozen=True)
class WorldModelSizes:
    """The sizes of :class:`WorldModel`: the spaces' dims, the model fields of
    ``algorithm.tdmpc2`` (:meth:`of`; their defaults and ranges live in
    :class:`~bidirpen_ray.config.schema.TDMPC2Settings`), the number of directions, and Hansen et
    al.'s constants that no experiment sets (encoder depth, two-hot support, Q dropout, the
    policy's log-std range)."""

    obs_dim: int
    action_dim: int
    latent_dim: int
    enc_dim: int
    mlp_dim: int
    simnorm_dim: int
    num_q: int
    num_bins: int
    activation: str
    num_directions: int = 1
    num_enc_layers: int = 2
    vmin: float = -10.0
    vmax: float = 10.0
    q_dropout: float = 0.01
    log_std_min: float = -10.0
    log_std_max: float = 2.0

    @classmethod
    def of(
        cls, settings: TDMPC2Settings, obs_dim: int, action_dim: int, num_directions: int = 1
    ) -> WorldModelSizes:
        """The model's view of ``algorithm.tdmpc2`` (same field names) for these spaces."""
        model = {f.name for f in fields(cls)} & set(type(settings).model_fields)
        return cls(
            obs_dim=obs_dim,
            action_dim=action_dim,
            num_directions=num_directions,
            **{name: getattr(settings, name) for name in model},
        )

    def __post_init__(self) -> None:
        for name in ("obs_dim", "action_dim", "num_enc_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"world model: {name} must be >= 1, got {getattr(self, name)}")
        if self.num_directions not in (1, 2):
            raise ValueError(f"world model: num_directions is 1 or 2, got {self.num_directions}")


class SimNorm(nn.Module):
    """Softmax over consecutive groups of ``group`` latent dimensions (Hansen et al. §3.2)."""

    def __init__(self, group: int) -> None:
        super().__init__()
        self.group = group

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        return functional.softmax(x.reshape(*shape[:-1], -1, self.group), dim=-1).reshape(shape)


#: The hidden activations :class:`WorldModelSizes` accepts.
ACTIVATIONS = ("mish", "silu")


def make_activation(name: str) -> nn.Module:
    """``mish`` (Hansen et al.) or ``silu`` (x·σ(x), its close relative: about 11× faster on
    CPU, where PyTorch has no vectorised Mish kernel; docs/method.md "TD-MPC2",
    "Sizes for CPU")."""
    if name == "mish":
        return nn.Mish()
    if name == "silu":
        return nn.SiLU()
    raise ValueError(f"world model: activation is one of {ACTIVATIONS}, got {name!r}")


def normed_mlp(
    n_in: int, hidden: list[int], n_out: int, last: nn.Module | None, activation: str = "mish"
) -> nn.Sequential:
    """``Linear → LayerNorm → activation`` per hidden layer; the last layer is ``Linear →
    LayerNorm → last`` when ``last`` is given (SimNorm), else a plain ``Linear``."""
    layers: list[nn.Module] = []
    for a, b in zip([n_in, *hidden[:-1]], hidden, strict=True):
        layers += [nn.Linear(a, b), nn.LayerNorm(b), make_activation(activation)]
    if last is not None:
        layers += [nn.Linear(hidden[-1], n_out), nn.LayerNorm(n_out), last]
    else:
        layers.append(nn.Linear(hidden[-1], n_out))
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """``n`` independent ``Linear(n_in, n_out)`` layers run as one batched matmul.

    Input ``[n, B, n_in]`` (or ``[B, n_in]``, broadcast to every member), output ``[n, B, n_out]``;
    ``members`` (indices) runs only those members. Each member starts as ``nn.Linear`` would
    (Kaiming-uniform weights, uniform bias).
    """

    def __init__(self, n: int, n_in: int, n_out: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, n_in, n_out))
        self.bias = nn.Parameter(torch.empty(n, 1, n_out))
        bound = 1 / math.sqrt(n_in)
        nn.init.uniform_(self.weight, -bound, bound)  # = kaiming_uniform_(a=√5) of nn.Linear
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        weight = self.weight if members is None else self.weight[members]
        bias = self.bias if members is None else self.bias[members]
        if x.dim() == 2:
            x = x.expand(weight.shape[0], *x.shape)
        return torch.baddbmm(bias, x, weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm with a gain and bias per ensemble member (``[n, B, d]`` input)."""

    def __init__(self, n: int, d: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, 1, d))
        self.bias = nn.Parameter(torch.zeros(n, 1, d))

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        weight = self.weight if members is None else self.weight[members]
        bias = self.bias if members is None else self.bias[members]
        return functional.layer_norm(x, x.shape[-1:]) * weight + bias


class QEnsemble(nn.Module):
    """``n`` Q heads ``[z, a] → logits over bins``: two normed layers (dropout after the first
    linear layer), then a zeroed output layer."""

    def __init__(
        self, n: int, n_in: int, mlp_dim: int, num_bins: int, dropout: float, activation: str
    ) -> None:
        super().__init__()
        self.n = n
        self.layers = nn.ModuleList(
            [EnsembleLinear(n, n_in, mlp_dim), EnsembleLinear(n, mlp_dim, mlp_dim)]
        )
        self.norms = nn.ModuleList([EnsembleLayerNorm(n, mlp_dim), EnsembleLayerNorm(n, mlp_dim)])
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.activation = make_activation(activation)
        self.out = EnsembleLinear(n, mlp_dim, num_bins)
        with torch.no_grad():
            self.out.weight.zero_()

    def forward(self, za: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """``[..., n_in]`` → ``[n, ..., num_bins]`` (``[len(members), ...]`` for a subset)."""
        lead = za.shape[:-1]
        x = za.reshape(-1, za.shape[-1])
        for i, (layer, norm) in enumerate(zip(self.layers, self.norms, strict=True)):
            x = layer(x, members)
            if i == 0:
                x = self.dropout(x)
            x = self.activation(norm(x, members))
        out = self.out(x, members)
        return out.reshape(out.shape[0], *lead, out.shape[-1])


class PolicySample(NamedTuple):
    """One draw of the policy prior: the squashed action, its log-probability ``[..., 1]`` and
    the squashed mean (the deterministic action)."""

    action: torch.Tensor
    log_prob: torch.Tensor
    mean: torch.Tensor


class WorldModel(nn.Module):
    """Encoder, latent dynamics, reward head, Q ensemble (+ EMA target) and policy prior."""

    def __init__(self, sizes: WorldModelSizes) -> None:
        super().__init__()
        self.sizes = s = sizes
        self.two_hot = TwoHot(s.num_bins, s.vmin, s.vmax)
        simnorm = SimNorm(s.simnorm_dim)
        za = s.latent_dim + s.action_dim
        act = s.activation
        hidden = [s.mlp_dim, s.mlp_dim]
        self.encoder = normed_mlp(
            s.obs_dim, [s.enc_dim] * max(s.num_enc_layers - 1, 1), s.latent_dim, simnorm, act
        )
        self.dynamics = normed_mlp(za, hidden, s.latent_dim, SimNorm(s.simnorm_dim), act)
        self.reward_head = normed_mlp(za, hidden, s.num_bins, None, act)
        reward_out = self.reward_head[-1]
        assert isinstance(reward_out, nn.Linear)
        with torch.no_grad():  # Hansen et al. zero the reward and Q outputs
            reward_out.weight.zero_()
        self.policy = normed_mlp(s.latent_dim, hidden, 2 * s.action_dim, None, act)
        self.q_heads = QEnsemble(
            s.num_directions * s.num_q, za, s.mlp_dim, s.num_bins, s.q_dropout, act
        )
        self.target_q_heads = copy.deepcopy(self.q_heads).requires_grad_(False)

    # -- the model ---------------------------------------------------------------------------
    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """``h(s)``: ``[..., obs_dim]`` → ``[..., latent_dim]`` on the SimNorm simplices."""
        return self.encoder(obs)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """``d(z, a)``: the next latent."""
        return self.dynamics(torch.cat([z, a], dim=-1))

    def reward_logits(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """``R(z, a)`` as logits over the two-hot bins, ``[..., num_bins]``."""
        return self.reward_head(torch.cat([z, a], dim=-1))

    def reward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """``R(z, a)`` decoded to a scalar, ``[..., 1]``."""
        return self.two_hot.decode(self.reward_logits(z, a))

    def pi(self, z: torch.Tensor, deterministic: bool = False) -> PolicySample:
        """A reparameterised draw of the policy prior at ``z`` (actions in [−1, 1])."""
        s = self.sizes
        mean, raw_log_std = self.policy(z).chunk(2, dim=-1)
        log_std = s.log_std_min + 0.5 * (s.log_std_max - s.log_std_min) * (
            torch.tanh(raw_log_std) + 1
        )
        eps = torch.zeros_like(mean) if deterministic else torch.randn_like(mean)
        x = mean + eps * log_std.exp()
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        action = torch.tanh(x)
        # The tanh change of variables (Haarnoja et al. 2018, appendix C).
        log_prob = log_prob - torch.log(functional.relu(1 - action.pow(2)) + 1e-6).sum(
            -1, keepdim=True
        )
        return PolicySample(action, log_prob, torch.tanh(mean))

    # -- the value ensemble --------------------------------------------------------------------
    def q_logits(self, z: torch.Tensor, a: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Every head's logits, ``[num_directions, num_q, ..., num_bins]``."""
        heads = self.target_q_heads if target else self.q_heads
        out = heads(torch.cat([z, a], dim=-1))
        return out.reshape(self.sizes.num_directions, self.sizes.num_q, *out.shape[1:])

    def direction_q(
        self, z: torch.Tensor, a: torch.Tensor, reduce: str = "min", target: bool = False
    ) -> torch.Tensor:
        """Each direction's Q, ``[num_directions, ..., 1]``: two heads drawn at random, their
        minimum (``reduce="min"``) or mean (``"avg"``)."""
        if reduce not in ("min", "avg"):
            raise ValueError(f"reduce is 'min' or 'avg', got {reduce!r}")
        s = self.sizes
        pair = torch.randperm(s.num_q, device=z.device)[:2]
        # Only the drawn heads run (the same pair in each direction).
        members = (
            torch.arange(s.num_directions, device=z.device)[:, None] * s.num_q + pair
        ).flatten()
        heads = self.target_q_heads if target else self.q_heads
        logits = heads(torch.cat([z, a], dim=-1), members)
        values = self.two_hot.decode(logits.reshape(s.num_directions, 2, *logits.shape[1:]))
        return values.min(dim=1).values if reduce == "min" else values.mean(dim=1)

    def q_value(
        self,
        z: torch.Tensor,
        a: torch.Tensor,
        alpha: float = 1.0,
        reduce: str = "avg",
        target: bool = False,
    ) -> torch.Tensor:
        """``Q_C = α Q_F + (1 − α) Q_R`` (just Q with one direction), ``[..., 1]``."""
        values = self.direction_q(z, a, reduce, target)
        if self.sizes.num_directions == 1:
            return values[FORWARD]
        return alpha * values[FORWARD] + (1 - alpha) * values[REVERSE]

    @torch.no_grad()
    def soft_update_target(self, tau: float) -> None:
        """``θ' ← (1 − τ) θ' + τ θ`` for the target Q heads (Hansen et al.: τ = 0.01)."""
        for target, online in zip(
            self.target_q_heads.parameters(), self.q_heads.parameters(), strict=True
        ):
            target.lerp_(online, tau)
