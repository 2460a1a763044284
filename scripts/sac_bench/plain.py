"""The plain-PyTorch SAC/RLPD update, the CleanRL way: one function, :func:`sac_update`.

* actor: obs → [256]×3 ReLU → (mean, log σ), log σ clamped to [-5, 2] (RLlib's
  ``TorchSquashedGaussian.from_logits``), a = tanh(mean + σ·ε), log π with the tanh Jacobian;
* critics: E members [256]×3 (Linear → LayerNorm → ReLU), input obs‖action, output 1; Polyak
  targets (τ = 0.005);
* target y = r + γ(1 − d) min over a random M-subset of Q'_i(s', a'), a' ~ π(·|s') (REDQ/RLPD;
  RFCL has no entropy backup, ``backup_entropy`` adds −α log π(a'|s'));
* critic: MSE on every member; actor (every ``actor_update_freq``-th step): α log π − mean_i
  Q_i(s, ã); learnable log α towards the target entropy −|A|/2; Adam, lr 3e-4.

:func:`self_check` checks that the batched ensemble equals the loop on the same weights and that
log π equals RLlib's ``TorchSquashedGaussian``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn
from torch.nn import functional as nnf

from .nets import BatchedCritics, Critics, LoopCritics, Sizes, actor_mlp
from .timing import PHASE, Case

#: RLlib's clamp of log σ (``MIN_LOG_NN_OUTPUT``/``MAX_LOG_NN_OUTPUT`` in ``ray.rllib.utils.numpy``,
#: used by ``TorchSquashedGaussian.from_logits``); checked against RLlib in :func:`self_check`.
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
LOG_2 = math.log(2.0)

ADAM_MODES = ("default", "foreach", "fused")
POLYAK_MODES = ("loop", "lerp")
CRITIC_LOSSES = ("mse", "huber")
ACTOR_QS = ("mean", "min")


@dataclasses.dataclass(frozen=True)
class PlainSpec:
    """One plain update's settings (RFCL/RLPD defaults; RLlib's SAC: see
    :func:`~sac_bench.learners.stock_semantics`).

    Attributes:
        ensemble: E, number of critics.
        subset: M, the target's min runs over a random M-subset of the E target critics.
        layer_norm: LayerNorm after every hidden Linear of each critic.
        batched: stacked-weight ensemble (True) or a Python loop over E modules (False).
        actor_update_freq: actor and α are updated on every k-th step.
        backup_entropy: subtract α log π(a'|s') in the target (SAC; RFCL: off).
        critic_loss: ``mse`` (RLPD) or ``huber`` (RLlib's SAC, δ = 1).
        actor_q: the actor maximises the ensemble ``mean`` (RLPD) or ``min`` (SAC's twin Q).
        adam: torch's ``default`` (the for-loop kernel on CPU), ``foreach`` or ``fused``.
        polyak: CleanRL's per-parameter ``loop`` or one ``torch._foreach_lerp_`` (``lerp``).
    """

    ensemble: int = 2
    subset: int = 2
    layer_norm: bool = True
    batched: bool = True
    actor_update_freq: int = 1
    backup_entropy: bool = False
    critic_loss: str = "mse"
    actor_q: str = "mean"
    adam: str = "default"
    polyak: str = "loop"
    gamma: float = 0.9
    tau: float = 0.005
    lr: float = 3e-4

    @classmethod
    def of_rlpd(cls, config: Any, **extra: Any) -> PlainSpec:
        """The plain update of a built ``BidirRLPDConfig``: its ``rlpd`` section and γ, plus
        ``extra`` fields (``tau``, ``lr`` …)."""
        rlpd = config.rlpd
        return cls(
            ensemble=rlpd.critic_ensemble_size,
            subset=rlpd.critic_subset_size,
            layer_norm=rlpd.layer_norm,
            batched=True,
            actor_update_freq=rlpd.actor_update_every,
            backup_entropy=rlpd.backup_entropy,
            gamma=config.gamma,
            **extra,
        )

    def __post_init__(self) -> None:
        checks = {
            "adam": (self.adam, ADAM_MODES),
            "polyak": (self.polyak, POLYAK_MODES),
            "critic_loss": (self.critic_loss, CRITIC_LOSSES),
            "actor_q": (self.actor_q, ACTOR_QS),
        }
        for name, (value, allowed) in checks.items():
            if value not in allowed:
                raise ValueError(f"PlainSpec.{name} must be one of {allowed}, got {value!r}")
        if not 1 <= self.subset <= self.ensemble:
            raise ValueError(
                f"PlainSpec.subset must lie in [1, ensemble={self.ensemble}], got {self.subset}"
            )
        if self.actor_update_freq < 1:
            raise ValueError(
                f"PlainSpec.actor_update_freq must be >= 1, got {self.actor_update_freq}"
            )


def adam(params: Sequence[torch.Tensor], spec: PlainSpec) -> torch.optim.Adam:
    """Adam with lr 3e-4 in the kernel ``spec.adam`` names."""
    kwargs: dict[str, Any] = {"foreach": spec.adam == "foreach"}
    if spec.adam == "fused":
        kwargs = {"fused": True}
    return torch.optim.Adam(list(params), lr=spec.lr, **kwargs)


@dataclasses.dataclass
class PlainSAC:
    """Everything :func:`sac_update` reads and changes."""

    spec: PlainSpec
    actor: nn.Module
    critics: Critics
    log_alpha: torch.Tensor
    target_entropy: float
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer
    alpha_opt: torch.optim.Optimizer

    @classmethod
    def build(
        cls,
        sizes: Sizes,
        spec: PlainSpec,
        *,
        actor: nn.Module | None = None,
        critics: Critics | None = None,
    ) -> PlainSAC:
        """RFCL's nets at ``sizes`` (or the given ``actor``/``critics``, e.g. an RLlib module's)."""
        if actor is None:
            actor = actor_mlp(sizes)
        if critics is None:
            kind = BatchedCritics if spec.batched else LoopCritics
            critics = kind.build(sizes, spec.ensemble, layer_norm=spec.layer_norm)
        log_alpha = torch.zeros(1, requires_grad=True)
        return cls(
            spec=spec,
            actor=actor,
            critics=critics,
            log_alpha=log_alpha,
            target_entropy=-sizes.act / 2.0,
            actor_opt=adam(list(actor.parameters()), spec),
            critic_opt=adam(critics.parameters(), spec),
            alpha_opt=adam([log_alpha], spec),
        )


def squashed_gaussian(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised a = tanh(μ + σ·ε) and log π(a|s) from the actor's ``[B, 2·|A|]`` output.

    log σ is clamped as RLlib's ``TorchSquashedGaussian.from_logits`` does; log π uses the stable
    form of the tanh Jacobian, log(1 − tanh²u) = 2(log 2 − u − softplus(−2u)).
    """
    mean, log_std = out.chunk(2, dim=-1)
    log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
    eps = torch.randn_like(mean)
    u = mean + log_std.exp() * eps
    log_prob = (-0.5 * eps.square() - log_std - HALF_LOG_2PI).sum(-1)
    jacobian = (2.0 * (LOG_2 - u - nnf.softplus(-2.0 * u))).sum(-1)
    return torch.tanh(u), log_prob - jacobian


Batch = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def random_batch(sizes: Sizes, seed: int = 0) -> Batch:
    """(obs, act, reward, next_obs, terminated) of ``sizes.batch`` random transitions, float32."""
    gen = torch.Generator().manual_seed(seed)
    n = sizes.batch
    return (
        torch.randn(n, sizes.obs, generator=gen),
        torch.rand(n, sizes.act, generator=gen) * 2 - 1,
        torch.randn(n, generator=gen),
        torch.randn(n, sizes.obs, generator=gen),
        (torch.rand(n, generator=gen) < 0.02).float(),
    )


def sac_update(sac: PlainSAC, batch: Batch, step: int) -> dict[str, torch.Tensor]:
    """One SAC/RLPD gradient update (critic every step, actor and α every k-th), CleanRL style.

    The :data:`PHASE` labels name the phases for ``bench_sac_profile.py`` and the RLlib
    side-by-side.
    Returns the losses, detached.
    """
    spec, critics = sac.spec, sac.critics
    obs, act, rew, next_obs, done = batch
    alpha = sac.log_alpha.detach().exp()

    # Critic: y = r + γ(1 − d) min_{i ∈ random M-subset} Q'_i(s', a'), a' ~ π(·|s').
    with PHASE("critic target"), torch.no_grad():
        next_act, next_logp = squashed_gaussian(sac.actor(next_obs))
        q_next = critics.q_target(next_obs, next_act)
        if spec.subset < spec.ensemble:
            q_next = q_next[torch.randperm(spec.ensemble)[: spec.subset]]
        v_next = q_next.min(dim=0).values
        if spec.backup_entropy:
            v_next = v_next - alpha * next_logp
        target = rew + spec.gamma * (1.0 - done) * v_next
    with PHASE("critic forward + loss"):
        q = critics.q(obs, act, grad_params=True)
        target = target.expand_as(q)
        if spec.critic_loss == "mse":
            per_member = nnf.mse_loss(q, target, reduction="none").mean(dim=1)
        else:
            per_member = nnf.huber_loss(q, target, reduction="none", delta=1.0).mean(dim=1)
        critic_loss = per_member.sum()
    with PHASE("critic backward"):
        sac.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
    with PHASE("critic adam"):
        sac.critic_opt.step()
    losses = {"critic": critic_loss.detach()}

    # Actor and temperature: α log π(ã|s) − mean_i Q_i(s, ã), ã ~ π(·|s) reparameterised.
    if step % spec.actor_update_freq == 0:
        with PHASE("actor forward + loss"):
            new_act, logp = squashed_gaussian(sac.actor(obs))
            q_pi = critics.q(obs, new_act, grad_params=False)
            q_pi = q_pi.mean(dim=0) if spec.actor_q == "mean" else q_pi.min(dim=0).values
            actor_loss = (alpha * logp - q_pi).mean()
        with PHASE("actor backward"):
            sac.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
        with PHASE("actor adam"):
            sac.actor_opt.step()
        with PHASE("alpha"):
            alpha_loss = -(sac.log_alpha.exp() * (logp.detach() + sac.target_entropy)).mean()
            sac.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            sac.alpha_opt.step()
        losses.update(actor=actor_loss.detach(), alpha=alpha_loss.detach())

    # Polyak targets.
    with PHASE("polyak"), torch.no_grad():
        params, targets = critics.parameters(), critics.target_parameters()
        if spec.polyak == "lerp":
            torch._foreach_lerp_(targets, params, spec.tau)
        else:
            for p, t in zip(params, targets, strict=True):
                t.copy_(spec.tau * p + (1.0 - spec.tau) * t)
    return losses


def plain_case(name: str, sizes: Sizes, spec: PlainSpec, seed: int = 0) -> Case:
    torch.manual_seed(seed)
    sac = PlainSAC.build(sizes, spec)
    batch = random_batch(sizes, seed)
    return Case(name, lambda step: sac_update(sac, batch, step))


def self_check(sizes: Sizes) -> None:
    """The batched ensemble equals the loop on the same weights, log π equals RLlib's
    ``TorchSquashedGaussian`` on the same pre-squash sample, and the clamp is RLlib's.

    Raises:
        AssertionError: any mismatch (then no number of this script is to be trusted).
    """
    from ray.rllib.core.distribution.torch.torch_distribution import TorchSquashedGaussian
    from ray.rllib.utils.numpy import MAX_LOG_NN_OUTPUT, MIN_LOG_NN_OUTPUT

    assert (LOG_STD_MIN, LOG_STD_MAX) == (MIN_LOG_NN_OUTPUT, MAX_LOG_NN_OUTPUT)
    torch.manual_seed(0)
    loop = LoopCritics.build(sizes, 3, layer_norm=True)
    with torch.no_grad():  # non-trivial LayerNorm affine
        for m in loop.members.modules():
            if isinstance(m, nn.LayerNorm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.5, 0.5)
    batched = BatchedCritics.from_loop(loop, layer_norm=True)
    obs, act, *_ = random_batch(sizes)
    with torch.no_grad():
        diff = (
            (loop.q(obs, act, grad_params=True) - batched.q(obs, act, grad_params=True)).abs().max()
        )
    assert float(diff) < 1e-4, f"batched critics differ from the loop by {float(diff)}"
    out = torch.randn(sizes.batch, 2 * sizes.act) * 3
    torch.manual_seed(1)
    a, logp = squashed_gaussian(out)
    torch.manual_seed(1)
    mean, log_std = out.chunk(2, dim=-1)
    u = mean + log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp() * torch.randn_like(mean)
    dist = TorchSquashedGaussian.from_logits(out)
    reference = dist._squashed_logp(u)
    assert torch.allclose(a, dist._squash(u), atol=1e-6), "squashed action differs from RLlib's"
    assert torch.allclose(logp, reference, rtol=1e-4, atol=1e-3), (
        f"log π differs from RLlib's by {float((logp - reference).abs().max())}"
    )
