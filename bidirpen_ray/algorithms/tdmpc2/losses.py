"""TD-MPC2's losses (Hansen et al. 2024, §3.2–3.3; paper §VI.D). Ray-free.

On a batch of sub-trajectories ``s_0 … s_H``, ``a_0 … a_{H−1}``, ``r'_0 … r'_{H−1}`` (r' the
shaped reward r − ρ·p_t of docs/method.md, "TD-MPC2", computed before the data reach the buffer):

* the latent rollout ``z_0 = h(s_0)``, ``z_{t+1} = d(z_t, a_t)``;
* **consistency**: ``Σ_t ρ^t ‖z_{t+1} − sg(h(s_{t+1}))‖²`` (mean over latent dims);
* **reward**: ``Σ_t ρ^t CE(R(z_t, a_t), two-hot(r'_t))``;
* **value**: ``Σ_t ρ^t Σ_i CE(Q_i(z_t, a_t), two-hot(r'_t + γ (1 − done_t) Q̄(z'_t, π(z'_t))))``
  with ``z'_t = sg(h(s_{t+1}))`` and ``Q̄`` the EMA target (min of two heads drawn at random); with
  two directions each direction's heads learn from its own episodes and bootstrap from its own
  target heads;
* weighted ``c_cons · consistency + c_rew · reward + c_val · value`` (Hansen et al.: 20, 0.1,
  0.1), each divided by H;
* the **policy prior**: ``−Σ_t ρ^t (Q_C(z_t, π(z_t)) / S + β_H · H[π(·|z_t)])`` on detached
  latents, with ``S`` the running 5th–95th percentile range of Q (:class:`RunningScale`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch.nn import functional

from bidirpen_ray.algorithms.tdmpc2.world_model import WorldModel

if TYPE_CHECKING:
    from bidirpen_ray.config.schema import TDMPC2Settings


@dataclass(frozen=True)
class LossCoefficients:
    """The loss weights of ``algorithm.tdmpc2`` (:meth:`of`; their defaults and ranges live in
    :class:`~bidirpen_ray.config.schema.TDMPC2Settings`, Hansen et al.'s) and the TD targets'
    discount γ (``algorithm.gamma``).

    Attributes:
        consistency_coef / reward_coef / value_coef: the world model's three terms.
        entropy_coef: β_H of the policy prior's entropy bonus.
        rho: ρ, the decay of every term over the horizon (not the penalty's ρ).
        discount: γ of the TD targets.
    """

    consistency_coef: float
    reward_coef: float
    value_coef: float
    entropy_coef: float
    rho: float
    discount: float

    @classmethod
    def of(cls, settings: TDMPC2Settings, discount: float) -> LossCoefficients:
        """The losses' view of ``algorithm.tdmpc2`` (same field names) with γ."""
        weights = {f.name for f in fields(cls)} - {"discount"}
        return cls(**{name: getattr(settings, name) for name in weights}, discount=discount)


class SubTrajectories(NamedTuple):
    """A batch of ``B`` sub-trajectories of horizon ``H`` (time first, as Hansen et al.).

    Attributes:
        obs: ``[H + 1, B, obs_dim]``.
        actions: ``[H, B, A]`` in [−1, 1].
        rewards: ``[H, B, 1]``, the shaped reward r'.
        terminated: ``[H, B, 1]``, 1 where the step ended its episode by termination.
        direction: ``[B]`` long, the direction of each sub-trajectory's episode (0 forward,
            1 reverse); ``None`` with one direction.
    """

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    direction: torch.Tensor | None = None


def rho_weights(horizon: int, rho: float, like: torch.Tensor) -> torch.Tensor:
    """``[ρ^0, …, ρ^{H−1}]``."""
    return rho ** torch.arange(horizon, device=like.device, dtype=like.dtype)


class WorldModelLoss(NamedTuple):
    """The joint loss and its parts (each already divided by H); ``latents`` ``[H + 1, B, L]``
    is the rollout, detached, for the policy prior's loss."""

    total: torch.Tensor
    consistency: torch.Tensor
    reward: torch.Tensor
    value: torch.Tensor
    latents: torch.Tensor


@torch.no_grad()
def td_targets(
    model: WorldModel, next_z: torch.Tensor, batch: SubTrajectories, discount: float
) -> torch.Tensor:
    """``r' + γ (1 − done) Q̄(z', π(z'))`` per direction, ``[D, H, B, 1]``."""
    action = model.pi(next_z)[0]
    bootstrap = model.direction_q(next_z, action, reduce="min", target=True)
    return batch.rewards + discount * (1 - batch.terminated) * bootstrap


def world_model_loss(
    model: WorldModel, batch: SubTrajectories, c: LossCoefficients
) -> WorldModelLoss:
    """The joint consistency / reward / value loss (module docstring)."""
    horizon = batch.actions.shape[0]
    with torch.no_grad():
        next_z = model.encode(batch.obs[1:])
    targets = td_targets(model, next_z, batch, c.discount)
    weights = rho_weights(horizon, c.rho, batch.rewards)
    z = model.encode(batch.obs[0])
    latents = [z]
    consistency = torch.zeros((), device=z.device)
    for t in range(horizon):
        z = model.next(z, batch.actions[t])
        consistency = consistency + weights[t] * functional.mse_loss(z, next_z[t])
        latents.append(z)
    zs = torch.stack(latents[:-1])  # z_0 … z_{H−1}: where R and Q are asked
    reward_ce = model.two_hot.cross_entropy(model.reward_logits(zs, batch.actions), batch.rewards)
    reward = (weights[:, None, None] * reward_ce).mean(dim=(1, 2)).sum()
    q_logits = model.q_logits(zs, batch.actions)  # [D, Q, H, B, bins]
    value_ce = model.two_hot.cross_entropy(q_logits, targets.unsqueeze(1))  # [D, Q, H, B, 1]
    if batch.direction is None or model.sizes.num_directions == 1:
        mask = torch.ones_like(value_ce[:1, :1])
    else:  # each direction's heads on that direction's episodes only
        directions = torch.arange(model.sizes.num_directions, device=z.device)
        mask = (batch.direction[None, :] == directions[:, None]).to(value_ce.dtype)
        mask = mask[:, None, None, :, None]
    per_head = (mask * value_ce).sum(dim=(3, 4)) / mask.sum(dim=(3, 4)).clamp(min=1)
    value = (weights * per_head).sum(-1).sum(0).mean()  # Σ_t ρ^t, Σ directions, mean heads
    consistency, reward, value = consistency / horizon, reward / horizon, value / horizon
    total = c.consistency_coef * consistency + c.reward_coef * reward + c.value_coef * value
    return WorldModelLoss(total, consistency, reward, value, torch.stack(latents).detach())


class RunningScale:
    """The running 5th–95th percentile range of Q that normalises the policy prior's loss
    (Hansen et al.): an EMA with rate ``tau`` (``algorithm.tdmpc2.tau``), never below 1 when
    used."""

    def __init__(self, tau: float) -> None:
        self.tau = tau
        self.value = torch.ones(())

    def update(self, q: torch.Tensor) -> None:
        q = q.detach().float().flatten()
        spread = torch.quantile(q, 0.95) - torch.quantile(q, 0.05)
        self.value = self.value.to(q.device).lerp(spread, self.tau)

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        return q / torch.clamp(self.value.to(q.device), min=1.0)


def policy_prior_loss(
    model: WorldModel, latents: torch.Tensor, scale: RunningScale, c: LossCoefficients, alpha: float
) -> torch.Tensor:
    """``−Σ_t ρ^t mean(Q_C(z_t, π(z_t)) / S + β_H · H)`` over detached latents ``[H + 1, B, L]``;
    the Q heads get no gradient from it (only the policy does)."""
    sample = model.pi(latents)
    model.q_heads.requires_grad_(False)
    try:
        q = model.q_value(latents, sample.action, alpha=alpha, reduce="avg")
    finally:
        model.q_heads.requires_grad_(True)
    scale.update(q[0])
    entropy = -sample.log_prob
    objective = (scale(q) + c.entropy_coef * entropy).mean(dim=(1, 2))
    return -(rho_weights(latents.shape[0], c.rho, q) * objective).mean()
