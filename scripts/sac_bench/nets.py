"""Networks of the plain SAC/RLPD update: sizes, actor, critic ensembles, RLlib adapters.

The ensemble comes in two forms: a Python loop over E ``nn.Sequential`` critics
(:class:`LoopCritics`), and one batched network with stacked ``[E, in, out]`` weights
(``torch.baddbmm``, ``layer_norm`` without affine, then a per-member ``addcmul`` affine,
:class:`BatchedCritics`). :func:`module_nets` wraps a copy of an RLlib learner's own actor and
critics so the plain update can run on networks of identical sizes.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from collections.abc import Iterator, Sequence
from typing import Any, Protocol

import torch
from torch import nn
from torch.nn import functional as nnf


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Problem sizes (defaults: PickCube-v1, state obs, ``pd_joint_delta_pos``; RFCL's nets)."""

    obs: int = 42
    act: int = 8
    batch: int = 256
    hidden: tuple[int, ...] = (256, 256, 256)


class Critics(Protocol):
    """An ensemble of E critics Q_i(s, a) and their Polyak targets."""

    def q(self, obs: torch.Tensor, act: torch.Tensor, *, grad_params: bool) -> torch.Tensor:
        """Q_i(s, a) of every member, ``[E, B]``; ``grad_params=False``: no weight gradients."""
        ...

    def q_target(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Q'_i(s, a) of every target member, ``[E, B]`` (call under ``no_grad``)."""
        ...

    def parameters(self) -> list[torch.Tensor]:
        """The trained tensors (one Adam over all of them)."""
        ...

    def target_parameters(self) -> list[torch.Tensor]:
        """The target tensors, aligned with :meth:`parameters`."""
        ...


def critic_mlp(in_dim: int, hidden: Sequence[int], *, layer_norm: bool) -> nn.Sequential:
    """One critic: ``[Linear → LayerNorm? → ReLU] × len(hidden) → Linear(1)``."""
    layers: list[nn.Module] = []
    width = in_dim
    for size in hidden:
        layers.append(nn.Linear(width, size))
        if layer_norm:
            layers.append(nn.LayerNorm(size))
        layers.append(nn.ReLU())
        width = size
    layers.append(nn.Linear(width, 1))
    return nn.Sequential(*layers)


def actor_mlp(sizes: Sizes) -> nn.Sequential:
    """obs → [256]×3 ReLU → ``2·|A|`` (mean, log σ)."""
    layers: list[nn.Module] = []
    width = sizes.obs
    for size in sizes.hidden:
        layers += [nn.Linear(width, size), nn.ReLU()]
        width = size
    layers.append(nn.Linear(width, 2 * sizes.act))
    return nn.Sequential(*layers)


@contextlib.contextmanager
def frozen(params: Sequence[torch.Tensor]) -> Iterator[None]:
    """No weight gradients for ``params`` inside the block (RLlib's SAC does the same)."""
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


class LoopCritics:
    """E ``nn.Sequential`` critics, evaluated one after the other."""

    def __init__(self, members: Sequence[nn.Module]) -> None:
        self.members = nn.ModuleList(members)
        self.targets = copy.deepcopy(self.members).requires_grad_(False)

    @classmethod
    def build(cls, sizes: Sizes, ensemble: int, *, layer_norm: bool) -> LoopCritics:
        return cls(
            [
                critic_mlp(sizes.obs + sizes.act, sizes.hidden, layer_norm=layer_norm)
                for _ in range(ensemble)
            ]
        )

    def q(self, obs: torch.Tensor, act: torch.Tensor, *, grad_params: bool) -> torch.Tensor:
        x = torch.cat([obs, act], dim=-1)
        if grad_params:
            return torch.stack([m(x) for m in self.members]).squeeze(-1)
        with frozen(self.parameters()):
            return torch.stack([m(x) for m in self.members]).squeeze(-1)

    def q_target(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], dim=-1)
        return torch.stack([m(x) for m in self.targets]).squeeze(-1)

    def parameters(self) -> list[torch.Tensor]:
        return list(self.members.parameters())

    def target_parameters(self) -> list[torch.Tensor]:
        return list(self.targets.parameters())


class BatchedCritics:
    """E critics as one network: weights ``[E, in, out]``, biases and LN affine ``[E, 1, out]``.

    Layer l: ``h = baddbmm(b_l, h, W_l)`` (the first layer's shared input is expanded, not
    copied), then ``nnf.layer_norm`` without affine and ``h·γ_l + β_l`` per member, then ReLU.
    """

    def __init__(self, tensors: dict[str, list[torch.Tensor]], layer_norm: bool) -> None:
        self.layer_norm = layer_norm
        self.w = [t.requires_grad_(True) for t in tensors["w"]]
        self.b = [t.requires_grad_(True) for t in tensors["b"]]
        self.g = [t.requires_grad_(True) for t in tensors["g"]]
        self.beta = [t.requires_grad_(True) for t in tensors["beta"]]
        self._targets = [t.detach().clone() for t in self.parameters()]

    @classmethod
    def from_loop(cls, loop: LoopCritics, *, layer_norm: bool) -> BatchedCritics:
        """Stack the members of ``loop`` (same init as ``nn.Linear``/``nn.LayerNorm``)."""
        tensors: dict[str, list[torch.Tensor]] = {"w": [], "b": [], "g": [], "beta": []}
        linears = [[m for m in seq.children() if isinstance(m, nn.Linear)] for seq in loop.members]
        norms = [[m for m in seq.children() if isinstance(m, nn.LayerNorm)] for seq in loop.members]
        for layer in range(len(linears[0])):
            members = [lin[layer] for lin in linears]
            tensors["w"].append(torch.stack([m.weight.detach().t() for m in members]).contiguous())
            tensors["b"].append(torch.stack([m.bias.detach()[None, :] for m in members]))
        if layer_norm:
            for layer in range(len(norms[0])):
                members_ln = [n[layer] for n in norms]
                tensors["g"].append(torch.stack([m.weight.detach()[None, :] for m in members_ln]))
                tensors["beta"].append(torch.stack([m.bias.detach()[None, :] for m in members_ln]))
        return cls({k: [t.clone() for t in v] for k, v in tensors.items()}, layer_norm)

    @classmethod
    def build(cls, sizes: Sizes, ensemble: int, *, layer_norm: bool) -> BatchedCritics:
        return cls.from_loop(
            LoopCritics.build(sizes, ensemble, layer_norm=layer_norm), layer_norm=layer_norm
        )

    def _forward(self, x: torch.Tensor, params: list[torch.Tensor]) -> torch.Tensor:
        n = len(self.w)
        w, b = params[:n], params[n : 2 * n]
        g, beta = params[2 * n : 2 * n + len(self.g)], params[2 * n + len(self.g) :]
        E = w[0].shape[0]
        h = x.unsqueeze(0).expand(E, *x.shape)
        for layer in range(n - 1):
            h = torch.baddbmm(b[layer], h, w[layer])
            if self.layer_norm:
                h = nnf.layer_norm(h, h.shape[-1:])
                h = torch.addcmul(beta[layer], h, g[layer])
            h = torch.relu(h)
        return torch.baddbmm(b[-1], h, w[-1]).squeeze(-1)

    def q(self, obs: torch.Tensor, act: torch.Tensor, *, grad_params: bool) -> torch.Tensor:
        params = self.parameters()
        if not grad_params:
            params = [p.detach() for p in params]
        return self._forward(torch.cat([obs, act], dim=-1), params)

    def q_target(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self._forward(torch.cat([obs, act], dim=-1), self._targets)

    def parameters(self) -> list[torch.Tensor]:
        return [*self.w, *self.b, *self.g, *self.beta]

    def target_parameters(self) -> list[torch.Tensor]:
        return self._targets


class ModuleCritics:
    """The critics of an RLlib SAC module (encoder + head per member), for a like-for-like plain
    update on the learner's own networks (``pairs``: ``(encoder, head)`` modules)."""

    def __init__(
        self,
        pairs: Sequence[tuple[nn.Module, nn.Module]],
        targets: Sequence[tuple[nn.Module, nn.Module]],
    ) -> None:
        from ray.rllib.core.columns import Columns
        from ray.rllib.core.models.base import ENCODER_OUT

        self._obs, self._act, self._out = Columns.OBS, Columns.ACTIONS, ENCODER_OUT
        self.pairs, self.targets = list(pairs), list(targets)
        self._params: list[torch.Tensor] = [
            p for pr in self.pairs for m in pr for p in m.parameters()
        ]
        self._target_params: list[torch.Tensor] = [
            p for pr in self.targets for m in pr for p in m.parameters()
        ]

    def _run(
        self, pairs: Sequence[tuple[nn.Module, nn.Module]], obs: torch.Tensor, act: torch.Tensor
    ) -> torch.Tensor:
        batch = {self._obs: obs, self._act: act}
        return torch.stack([head(enc(batch)[self._out]) for enc, head in pairs]).squeeze(-1)

    def q(self, obs: torch.Tensor, act: torch.Tensor, *, grad_params: bool) -> torch.Tensor:
        if grad_params:
            return self._run(self.pairs, obs, act)
        with frozen(self._params):
            return self._run(self.pairs, obs, act)

    def q_target(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self._run(self.targets, obs, act)

    def parameters(self) -> list[torch.Tensor]:
        return self._params

    def target_parameters(self) -> list[torch.Tensor]:
        return self._target_params


class ModuleActor(nn.Module):
    """The actor of an RLlib SAC-style module: ``pi(pi_encoder({obs}))``."""

    def __init__(self, module: Any) -> None:
        from ray.rllib.core.columns import Columns
        from ray.rllib.core.models.base import ENCODER_OUT

        super().__init__()
        self.encoder, self.head = module.pi_encoder, module.pi
        self._obs, self._out = Columns.OBS, ENCODER_OUT

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder({self._obs: obs})[self._out])


class EnsembleModuleCritics:
    """The batched critic ensemble of our RLPD module (``qf_ensemble``/``target_qf_ensemble``,
    :class:`~bidirpen_ray.algorithms.bidir_rlpd.torch.batched_ensemble.BatchedEnsembleMLP`)."""

    def __init__(self, module: Any) -> None:
        self.net, self.target = module.qf_ensemble, module.target_qf_ensemble
        self._params = list(self.net.parameters())
        self._target_params = list(self.target.parameters())

    def q(self, obs: torch.Tensor, act: torch.Tensor, *, grad_params: bool) -> torch.Tensor:
        x = torch.cat([obs, act], dim=-1)
        return self.net(x, detach_params=not grad_params).squeeze(-1)

    def q_target(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.target(torch.cat([obs, act], dim=-1)).squeeze(-1)

    def parameters(self) -> list[torch.Tensor]:
        return self._params

    def target_parameters(self) -> list[torch.Tensor]:
        return self._target_params


def module_nets(learner: Any) -> tuple[nn.Module, Critics]:
    """A copy of the learner's actor and critics, as the plain update's networks.

    RLlib's SAC module (stock SAC, BidirSAC) has twin ``qf_encoder``/``qf``,
    ``qf_twin_encoder``/``qf_twin`` with targets; our RLPD module has ``qf_ensemble`` and
    ``target_qf_ensemble``. Both have the actor ``pi_encoder``/``pi``.

    Raises:
        ValueError: a module with neither set of attributes.
    """
    from ray.rllib.core import DEFAULT_MODULE_ID

    module = copy.deepcopy(learner.module[DEFAULT_MODULE_ID])
    critics: Critics
    if hasattr(module, "qf_ensemble") and hasattr(module, "target_qf_ensemble"):
        critics = EnsembleModuleCritics(module)
    elif all(hasattr(module, n) for n in ("qf_encoder", "qf_twin_encoder", "target_qf_twin")):
        critics = ModuleCritics(
            [(module.qf_encoder, module.qf), (module.qf_twin_encoder, module.qf_twin)],
            [
                (module.target_qf_encoder, module.target_qf),
                (module.target_qf_twin_encoder, module.target_qf_twin),
            ],
        )
    else:
        raise ValueError(
            f"module {type(module).__name__} has neither SAC's twin Q nor an RLPD qf_ensemble"
        )
    return ModuleActor(module), critics
