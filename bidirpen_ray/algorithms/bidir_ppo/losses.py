"""The PPO family's losses: BidirPPO, PPO + KL and PPO-Lagrangian (docs/method.md). Ray-free.

On a minibatch of ``N`` rows (each a step of a sampled episode, PPO's bootstrap rows masked out
by ``loss_mask``), with r = π_θ(a|s) / π_old(a|s) and A' the advantages of GAE on the shaped
rewards r' = r − ρ p_t (§III.B; "L^{PPO-PEN}", §VI.A):

* the **clipped surrogate** ``min(r A', clip(r, 1 − ε, 1 + ε) A')``;
* the **critic** (§III.C, Fig. 6): with one value head ``(V − R)²``; with the dual heads
  ``½ (V_C − R)² + ½ (V_own − R)²``, ``V_C = α V_F + (1 − α) V_R`` the critic GAE bootstraps
  from and ``V_own`` the head of the row's direction; either clipped to ``[0, vf_clip]`` as
  RLlib's PPO does;
* the **objective** ``mean(−surrogate + c_vf · critic − c_H · H[π_θ])``, plus RLlib's adaptive
  ``c_KL · KL(π_old ‖ π_θ)`` when it is on;
* **PPO + KL** (§III.B, §VI.A): ``+ β · mean KL(π_θ ‖ π_target)``;
* **PPO-Lagrangian** (§VI.A baseline): the surrogate on ``(A^r − λ_L A^c) / (1 + λ_L)``, a cost
  critic ``c_vf · mean (V^c − R^c)²``, and after each update
  ``λ_L ← clip(λ_L + η (Ĵ_c − d), 0, λ_max)``.

Every mean is over the rows of ``loss_mask`` when it is given. The learners
(``torch/bidir_ppo_torch_learner.py``, ``ppo_lagrangian/torch/ppo_lagrangian_torch_learner.py``)
call these functions in the order listed: the order of the operations is the order autograd
accumulates gradients in, so it is part of what the functions promise.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import torch

#: Index of each head in the dual critic's ``[N, 2]`` output (§III.C, Fig. 6).
FORWARD_HEAD, REVERSE_HEAD = 0, 1


class ActionDistribution(Protocol):
    """What the losses use of an action distribution (RLlib's torch distributions have it)."""

    def logp(self, value: torch.Tensor) -> torch.Tensor: ...

    def entropy(self) -> torch.Tensor: ...

    def kl(self, other: ActionDistribution) -> torch.Tensor: ...


class PPOBatch(NamedTuple):
    """One minibatch of ``N`` rows, as the loss reads it.

    Attributes:
        actions: The sampled actions (``[N]`` discrete, ``[N, A]`` boxes).
        old_logp: ``[N]`` log π_old(a|s), recorded when the actions were sampled.
        advantages: ``[N]`` the advantages the surrogate weighs (A', or PPO-Lagrangian's
            combination, :func:`lagrangian_advantages`).
        value_targets: ``[N]`` the critic's regression targets (GAE's returns).
        loss_mask: ``[N]`` bool, the rows the means run over; ``None``: all rows.
        is_reverse: ``[N]`` bool, rows of reverse episodes (§III.C); ``None`` with one head.
    """

    actions: torch.Tensor
    old_logp: torch.Tensor
    advantages: torch.Tensor
    value_targets: torch.Tensor
    loss_mask: torch.Tensor | None = None
    is_reverse: torch.Tensor | None = None


class PolicyTerms(NamedTuple):
    """The actor's per-row terms (``[N]`` each) and the old-policy KL.

    Attributes:
        ratio: r = π_θ(a|s) / π_old(a|s).
        surrogate: ``min(r A', clip(r, 1 − ε, 1 + ε) A')``.
        entropy: H[π_θ(·|s)].
        kl_old: mean KL(π_old ‖ π_θ), a scalar; ``0 · Σ r`` when RLlib's adaptive KL is off.
    """

    ratio: torch.Tensor
    surrogate: torch.Tensor
    entropy: torch.Tensor
    kl_old: torch.Tensor


class CriticTerms(NamedTuple):
    """The critic's per-row terms (``[N]`` each).

    Attributes:
        values: The value GAE bootstraps from (V, or V_C with the dual heads).
        vf_loss: The squared errors before clipping.
        vf_loss_clipped: ``vf_loss`` clipped to ``[0, vf_clip_param]``.
    """

    values: torch.Tensor
    vf_loss: torch.Tensor
    vf_loss_clipped: torch.Tensor


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """The mean of ``x`` over the rows of ``mask`` (all rows when ``mask`` is None)."""
    return x.mean() if mask is None else x[mask].sum() / mask.sum()


def clipped_surrogate(
    advantages: torch.Tensor, ratio: torch.Tensor, clip_param: float
) -> torch.Tensor:
    """PPO's ``min(r A, clip(r, 1 − ε, 1 + ε) A)`` per row, ε = ``clip_param``."""
    return torch.min(
        advantages * ratio,
        advantages * torch.clamp(ratio, 1 - clip_param, 1 + clip_param),
    )


def policy_terms(
    batch: PPOBatch,
    current: ActionDistribution,
    previous: ActionDistribution,
    *,
    clip_param: float,
    use_kl_loss: bool,
) -> PolicyTerms:
    """The ratio, the clipped surrogate, the entropy and KL(π_old ‖ π_θ) of ``batch``.

    Args:
        batch: The minibatch.
        current: π_θ(·|s) of the rows.
        previous: π_old(·|s), the distribution the actions were sampled from.
        clip_param: ε of the surrogate.
        use_kl_loss: Whether RLlib's adaptive KL term is on (its KL is computed only then).
    """
    ratio = torch.exp(current.logp(batch.actions) - batch.old_logp)
    surrogate = clipped_surrogate(batch.advantages, ratio, clip_param)
    entropy = current.entropy()
    kl_old = (
        masked_mean(previous.kl(current), batch.loss_mask) if use_kl_loss else 0.0 * ratio.sum()
    )
    return PolicyTerms(ratio, surrogate, entropy, kl_old)


def combined_value(heads: torch.Tensor, alpha: float) -> torch.Tensor:
    """V_C = α V_F + (1 − α) V_R from the dual critic's ``[..., 2]`` heads (§III.C, Fig. 6)."""
    return alpha * heads[..., FORWARD_HEAD] + (1 - alpha) * heads[..., REVERSE_HEAD]


def clipped_value_loss(vf_loss: torch.Tensor, vf_clip_param: float) -> torch.Tensor:
    """RLlib's PPO value clip: the squared error clipped to ``[0, vf_clip_param]``."""
    return torch.clamp(vf_loss, 0, vf_clip_param)


def single_critic_terms(
    values: torch.Tensor, value_targets: torch.Tensor, *, vf_clip_param: float
) -> CriticTerms:
    """One value head: ``(V − R)²`` per row, and its clip."""
    vf_loss = torch.pow(values - value_targets, 2.0)
    return CriticTerms(values, vf_loss, clipped_value_loss(vf_loss, vf_clip_param))


def dual_critic_terms(
    heads: torch.Tensor,
    is_reverse: torch.Tensor,
    value_targets: torch.Tensor,
    *,
    alpha: float,
    vf_clip_param: float,
) -> CriticTerms:
    """The dual critic (§III.C, Fig. 6): ``½ (V_C − R)² + ½ (V_own − R)²`` per row, and its clip.

    Each head regresses on its own direction's targets, and V_C on all of them (the paper's
    "Φ ← Φ + η ∇ MSE(V_C(s), returns)"): without the V_C term the head of the other direction
    is never trained on a state yet still enters V_C there (docs/method.md, "PPO: dual value
    heads").

    Args:
        heads: ``[N, 2]``, V_F(s) in column :data:`FORWARD_HEAD`, V_R(s) in :data:`REVERSE_HEAD`.
        is_reverse: ``[N]`` bool, the rows of reverse episodes (their own head is V_R).
        value_targets: ``[N]`` the returns.
        alpha: α of V_C.
        vf_clip_param: The clip of the squared error.
    """
    own = torch.where(is_reverse, heads[..., REVERSE_HEAD], heads[..., FORWARD_HEAD])
    values = combined_value(heads, alpha)
    vf_loss = 0.5 * (torch.pow(values - value_targets, 2.0) + torch.pow(own - value_targets, 2.0))
    return CriticTerms(values, vf_loss, clipped_value_loss(vf_loss, vf_clip_param))


def ppo_objective(
    policy: PolicyTerms,
    critic: CriticTerms,
    loss_mask: torch.Tensor | None,
    *,
    vf_loss_coeff: float,
    entropy_coeff: float | torch.Tensor,
    kl_coeff: float | torch.Tensor | None,
) -> torch.Tensor:
    """``mean(−surrogate + c_vf · critic − c_H · H) + c_KL · KL(π_old ‖ π_θ)`` (RLlib's PPO).

    ``kl_coeff`` None: RLlib's adaptive KL term is off and nothing is added.
    """
    total = masked_mean(
        -policy.surrogate + vf_loss_coeff * critic.vf_loss_clipped - entropy_coeff * policy.entropy,
        loss_mask,
    )
    if kl_coeff is not None:
        total = total + kl_coeff * policy.kl_old
    return total


def kl_to_target(
    current: ActionDistribution, target: ActionDistribution, loss_mask: torch.Tensor | None
) -> torch.Tensor:
    """mean KL(π_θ ‖ π_target), the term β weighs in PPO + KL (§III.B objective, §VI.A)."""
    return masked_mean(current.kl(target), loss_mask)


def lagrangian_advantages(
    reward_advantages: torch.Tensor, cost_advantages: torch.Tensor, multiplier: torch.Tensor
) -> torch.Tensor:
    """PPO-Lagrangian's surrogate advantages ``(A^r − λ_L A^c) / (1 + λ_L)`` (§VI.A baseline;
    Ray et al. 2019, "Benchmarking Safe Exploration"). ``multiplier`` is λ_L, held fixed."""
    return (reward_advantages - multiplier * cost_advantages) / (1.0 + multiplier)


def cost_value_loss(
    cost_values: torch.Tensor, cost_value_targets: torch.Tensor, loss_mask: torch.Tensor | None
) -> torch.Tensor:
    """PPO-Lagrangian's cost critic: mean ``(V^c − R^c)²`` (not clipped)."""
    return masked_mean(torch.pow(cost_values - cost_value_targets, 2.0), loss_mask)


def updated_multiplier(
    multiplier: torch.Tensor,
    episode_cost: float,
    *,
    cost_limit: float,
    multiplier_lr: float,
    multiplier_max: float,
) -> torch.Tensor:
    """``clip(λ_L + η (Ĵ_c − d), 0, λ_max)``: the multiplier after one update (§VI.A baseline).

    Args:
        multiplier: λ_L.
        episode_cost: Ĵ_c, the mean episode penalty cost of the batch.
        cost_limit: d.
        multiplier_lr: η.
        multiplier_max: λ_max.
    """
    return torch.clamp(
        multiplier + multiplier_lr * (episode_cost - cost_limit), 0.0, multiplier_max
    )
