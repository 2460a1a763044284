"""MPPI planning in TD-MPC2's latent space (Hansen et al. 2024, §3.3; paper §VI.D). Ray-free.

For each env (batched), starting from the encoded observation ``z``:

1. ``num_pi_trajs`` action sequences come from the policy prior rolled through the dynamics;
   ``num_samples − num_pi_trajs`` from ``N(μ, σ)`` clipped to [−1, 1], where ``μ`` is the previous
   step's plan shifted by one step (warm start; its last step 0) and ``σ = max_std``.
2. Each sequence is scored by its latent return ``Σ_t γ^t R(z_t, a_t) + γ^H Q(z_H, π(z_H))``
   (the model's reward head, i.e. the *shaped* reward r' it learned; Q the direction mix).
3. The ``num_elites`` best update ``μ, σ`` with weights ``exp(temperature · (G − max G))``
   (σ clamped to ``[min_std, max_std]``); steps 1–3 repeat for ``iterations``.
4. The action is the first step of one elite drawn by those weights, plus ``σ₀``-noise when
   exploring.

Written here: no maintained library plans with a learned latent model in PyTorch.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, NamedTuple, Protocol

import torch

if TYPE_CHECKING:
    from bidirpen_ray.config.schema import TDMPC2Settings


class LatentModel(Protocol):
    """What the planner asks of a model (:class:`~.world_model.WorldModel` is one)."""

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor: ...

    def reward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor: ...

    def q_value(
        self, z: torch.Tensor, a: torch.Tensor, alpha: float = ..., reduce: str = ...
    ) -> torch.Tensor: ...

    def pi(self, z: torch.Tensor, deterministic: bool = ...) -> tuple[torch.Tensor, ...]: ...


@dataclass(frozen=True)
class MPPIConfig:
    """MPPI's settings: the planning fields of ``algorithm.tdmpc2`` (:meth:`of`; their defaults
    and ranges live in :class:`~bidirpen_ray.config.schema.TDMPC2Settings`) and the discount γ
    (``algorithm.gamma``)."""

    horizon: int
    iterations: int
    num_samples: int
    num_elites: int
    num_pi_trajs: int
    temperature: float
    min_std: float
    max_std: float
    discount: float

    @classmethod
    def of(cls, settings: TDMPC2Settings, discount: float) -> MPPIConfig:
        """The planner's view of ``algorithm.tdmpc2`` (same field names) with γ."""
        planning = {f.name for f in fields(cls)} - {"discount"}
        return cls(**{name: getattr(settings, name) for name in planning}, discount=discount)


class Plan(NamedTuple):
    """One planning call's result, per env.

    Attributes:
        action: ``[B, A]`` in [−1, 1]: what the env does now.
        mean: ``[B, H, A]``: the final μ (the next call's warm start, shifted).
        initial_value: ``[B]``: the mean latent return of the first iteration's samples.
        value: ``[B]``: the latent return of the mean sequence ``μ``; ``None`` unless the call
            asked for it (``with_value``: one more rollout, ~6 % of a call, that acting never
            needs).
    """

    action: torch.Tensor
    mean: torch.Tensor
    initial_value: torch.Tensor
    value: torch.Tensor | None = None


def shift_plan(mean: torch.Tensor) -> torch.Tensor:
    """The warm start: ``μ`` one step on, its last step 0 (``[B, H, A]``)."""
    return torch.cat([mean[:, 1:], torch.zeros_like(mean[:, :1])], dim=1)


@torch.no_grad()
def latent_return(
    model: LatentModel, z: torch.Tensor, actions: torch.Tensor, discount: float, alpha: float
) -> torch.Tensor:
    """``Σ_t γ^t R(z_t, a_t) + γ^H Q(z_H, π(z_H))`` for ``z [..., L]``, ``actions [..., H, A]``
    (``z`` broadcast over the samples); returns ``[...]``."""
    z = z.expand(*actions.shape[:-2], z.shape[-1])
    total = torch.zeros(actions.shape[:-2], device=actions.device)
    scale = 1.0
    for t in range(actions.shape[-2]):
        a = actions[..., t, :]
        total = total + scale * model.reward(z, a).squeeze(-1)
        z = model.next(z, a)
        scale *= discount
    terminal = model.q_value(z, model.pi(z)[0], alpha=alpha, reduce="avg").squeeze(-1)
    return total + scale * terminal


class MPPIPlanner:
    """Plans a batch of envs at once (``z [B, L]``); holds no state (the module keeps ``μ``)."""

    def __init__(self, config: MPPIConfig, action_dim: int) -> None:
        self.config = config
        self.action_dim = action_dim

    @torch.no_grad()
    def _policy_trajectories(self, model: LatentModel, z: torch.Tensor) -> torch.Tensor:
        """``[B, num_pi_trajs, H, A]``: the policy prior rolled through the dynamics."""
        c = self.config
        z = z.unsqueeze(1).expand(-1, c.num_pi_trajs, -1)
        steps = []
        for t in range(c.horizon):
            a = model.pi(z)[0]
            steps.append(a)
            if t + 1 < c.horizon:
                z = model.next(z, a)
        return torch.stack(steps, dim=2)

    @torch.no_grad()
    def plan(
        self,
        model: LatentModel,
        z: torch.Tensor,
        warm_start: torch.Tensor | None = None,
        explore: bool = True,
        alpha: float = 1.0,
        with_value: bool = False,
    ) -> Plan:
        """Plan from latents ``z [B, L]``; ``warm_start [B, H, A]`` is the previous call's
        ``mean`` (shifted here), ``None`` at an episode's first step; ``with_value`` also scores
        the final mean sequence (:attr:`Plan.value`)."""
        c = self.config
        batch, a_dim = z.shape[0], self.action_dim
        mean = (
            torch.zeros(batch, c.horizon, a_dim, device=z.device)
            if warm_start is None
            else shift_plan(warm_start)
        )
        std = torch.full_like(mean, c.max_std)
        pi_actions = self._policy_trajectories(model, z) if c.num_pi_trajs else None
        z_samples = z.unsqueeze(1)
        n_gauss = c.num_samples - c.num_pi_trajs
        initial_value = torch.zeros(batch, device=z.device)
        elite_actions = mean.unsqueeze(1)
        weights = torch.ones(batch, 1, device=z.device)
        for iteration in range(c.iterations):
            noise = torch.randn(batch, n_gauss, c.horizon, a_dim, device=z.device)
            gauss = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1, 1)
            actions = gauss if pi_actions is None else torch.cat([pi_actions, gauss], dim=1)
            value = latent_return(model, z_samples, actions, c.discount, alpha)  # [B, N]
            value = torch.nan_to_num(value, nan=-torch.inf)
            if iteration == 0:
                initial_value = value.mean(dim=1)
            elite_value, elite_index = value.topk(c.num_elites, dim=1)
            elite_actions = actions.gather(
                1, elite_index[..., None, None].expand(-1, -1, c.horizon, a_dim)
            )
            weights = torch.exp(
                c.temperature * (elite_value - elite_value.max(1, keepdim=True).values)
            )
            weights = weights / weights.sum(1, keepdim=True)
            w = weights[..., None, None]
            mean = (w * elite_actions).sum(1)
            std = ((w * (elite_actions - mean.unsqueeze(1)) ** 2).sum(1)).sqrt()
            std = std.clamp(c.min_std, c.max_std)
        chosen = torch.multinomial(weights, 1).squeeze(1)  # one elite, by its weight
        action = elite_actions[torch.arange(batch), chosen, 0]
        if explore:
            action = action + std[:, 0] * torch.randn_like(action)
        plan = Plan(action.clamp(-1, 1), mean, initial_value)
        if not with_value:
            return plan
        value = latent_return(model, z_samples, mean.unsqueeze(1), c.discount, alpha).squeeze(1)
        return plan._replace(value=value)
