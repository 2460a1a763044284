"""Gradient updates per second of a SAC/RLPD learner on CPU, against a plain-PyTorch update.

Issue 13 asks for a learner that is fast on CPU: our RLlib learner at ≥ 0.9 of the update rate of
a plain-PyTorch SAC/RLPD update of identical sizes (README "Method": RFCL's recipe, a LayerNorm
critic ensemble with the random-subset min target). The plain update is written here, the
CleanRL way -- one function, :func:`sac_update`, no framework:

* actor: obs → [256]×3 ReLU → (mean, log σ), log σ clamped to [-5, 2] (RLlib's
  ``TorchSquashedGaussian.from_logits``), a = tanh(mean + σ·ε), log π with the tanh Jacobian;
* critics: E members [256]×3 (Linear → LayerNorm → ReLU), input obs‖action, output 1; Polyak
  targets (τ = 0.005);
* target y = r + γ(1 − d) min over a random M-subset of Q'_i(s', a'), a' ~ π(·|s') (REDQ/RLPD;
  RFCL has no entropy backup, ``backup_entropy`` adds −α log π(a'|s'));
* critic: MSE on every member; actor (every ``actor_update_freq``-th step): α log π − mean_i
  Q_i(s, ã); learnable log α towards the target entropy −|A|/2; Adam, lr 3e-4.

The ensemble comes in two forms: a Python loop over E ``nn.Sequential`` critics, and one batched
network with stacked ``[E, in, out]`` weights (``torch.baddbmm``, ``layer_norm`` without affine,
then a per-member ``addcmul`` affine), the form the issue asks of our learner.

Every rate is gradient steps per second on one torch thread, timed by process CPU time
(``--clock cpu``, default: on a shared machine other jobs take the core away mid-block, which
wall time would count; ``--clock wall`` is there too), the median over ``--rounds`` rounds in
which the cases alternate (order rotated each round); every ratio is the median of within-round
ratios. Sections (``--section``, default all three):

* ``plain``: loop vs batched, actor every 1 and 2 steps, per E of ``--ensemble``.
* ``speedups``: cheap changes to the plain update at E = max(``--ensemble``), each as a ratio to
  it: Adam ``foreach=True``, Adam ``fused=True``, Polyak by ``torch._foreach_lerp_``, fused +
  lerp; and ``torch.compile`` of the whole update, in a subprocess with a time limit
  (``--compile-timeout`` s, 0 skips it).
* ``rllib``: the learner named by ``--learner`` against the plain update on *a copy of its own
  networks* (so the sizes are identical by construction; the plain loss mirrors the learner's:
  twin-Q Huber with entropy backup for the SAC learners, RLPD's for ``bidir_rlpd``), by layer:
  ``Learner.update(batch=...)`` on a ready torch batch (the cheapest legal call: no conversion,
  no connector), on a numpy batch, then the call our training loop makes --
  ``Learner.update(episodes=...)`` and ``LearnerGroup.update(episodes=...)`` for the SAC
  learners (RLlib's learner connector on replayed one-step episodes), ``LearnerGroup.update(
  batch=<n·B transition columns>, minibatch_size=B)`` for BidirRLPD (``--steps-per-call`` n).
  Then an instrumented run of that call splits one gradient step into RLlib's phases (exclusive
  ms), next to the plain update's phases, and times RLlib's ``isfinite`` gradient checks and its
  ``state_dict`` Polyak against one ``torch._foreach_lerp_``.

``--profile plain`` prints the top ops by self time of the plain batched update (E =
max(``--ensemble``)) from ``torch.profiler``, grouped into matmul / LayerNorm / copies /
elementwise / Python, the labelled phases and the matmul GFLOP/s; ``--profile rllib`` does the
same for the training call of ``--learner``.

Learners (``--learner``), on Box(42) → Box(8) with one local learner, built without an env:
``stock_sac`` (RLlib's own ``SACConfig``, fcnet [256]×3 ReLU), ``bidir_sac`` and ``bidir_rlpd``
(ours, built by the project's config path, PickCube-v1 with the penalty and the curriculum on;
``--set KEY=VALUE`` adds config overrides, ``--rlpd-actor-freq`` sets
``algorithm.rlpd.actor_update_every``, BidirRLPD runs once per E of ``--ensemble``;
``--no-nan-check`` builds the learner with ``torch_skip_nan_gradients=True``). The replayed data
are random, with the infos the penalty pieces read (direction, p_t, a*_t), so the §VI.E policy
term is on.

Usage:
    python scripts/bench_sac_update.py [--section plain speedups rllib] [--learner bidir_rlpd]
        [--ensemble 2 10] [--updates 8] [--warmup 3] [--rounds 5] [--json out.json]
    python scripts/bench_sac_update.py --profile plain --ensemble 10
    python scripts/bench_sac_update.py --profile rllib --learner bidir_rlpd --ensemble 10
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import logging
import math
import platform
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn
from torch.nn import functional as nnf
from torch.profiler import record_function

logger = logging.getLogger("bench_sac_update")

#: RLlib's clamp of log σ (``MIN_LOG_NN_OUTPUT``/``MAX_LOG_NN_OUTPUT`` in ``ray.rllib.utils.numpy``,
#: used by ``TorchSquashedGaussian.from_logits``); checked against RLlib in :func:`self_check`.
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
LOG_2 = math.log(2.0)

ADAM_MODES = ("default", "foreach", "fused")
POLYAK_MODES = ("loop", "lerp")
CRITIC_LOSSES = ("mse", "huber")
ACTOR_QS = ("mean", "min")
LEARNERS = ("stock_sac", "bidir_sac", "bidir_rlpd")
SECTIONS = ("plain", "speedups", "rllib")


# --------------------------------------------------------------------------------------------
# The plain update
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Problem sizes (defaults: PickCube-v1, state obs, ``pd_joint_delta_pos``; RFCL's nets)."""

    obs: int = 42
    act: int = 8
    batch: int = 256
    hidden: tuple[int, ...] = (256, 256, 256)


@dataclasses.dataclass(frozen=True)
class PlainSpec:
    """One plain update's settings (RFCL/RLPD defaults; RLlib's SAC: see :func:`stock_semantics`).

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


class Clock:
    """The timer of every rate: process CPU time (default; robust on a shared machine, where
    other jobs take the core away mid-block) or wall time (``--clock wall``)."""

    def __init__(self) -> None:
        self.now: Callable[[], float] = time.process_time

    def use(self, name: str) -> None:
        if name not in CLOCKS:
            raise ValueError(f"--clock must be one of {sorted(CLOCKS)}, got {name!r}")
        self.now = CLOCKS[name]


CLOCKS: dict[str, Callable[[], float]] = {"cpu": time.process_time, "wall": time.perf_counter}
CLOCK = Clock()


class PhaseClock:
    """``with PHASE(name):`` labels a phase for ``torch.profiler`` and, while ``seconds`` is a
    dict, adds its :data:`CLOCK` time there (a few µs per phase)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] | None = None

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        with record_function(name):
            if self.seconds is None:
                yield
                return
            tick = CLOCK.now()
            try:
                yield
            finally:
                self.seconds[name] = self.seconds.get(name, 0.0) + CLOCK.now() - tick


PHASE = PhaseClock()


def sac_update(sac: PlainSAC, batch: Batch, step: int) -> dict[str, torch.Tensor]:
    """One SAC/RLPD gradient update (critic every step, actor and α every k-th), CleanRL style.

    The :data:`PHASE` labels name the phases for ``--profile`` and the RLlib side-by-side.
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


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


class Case:
    """A named thing to time: ``run(step)`` performs one update; ``prepare(n)`` (outside the
    timer) readies the next ``n`` calls, e.g. fresh replay samples."""

    def __init__(
        self,
        name: str,
        run: Callable[[int], Any],
        prepare: Callable[[int], None] | None = None,
        *,
        steps_per_call: int = 1,
    ) -> None:
        self.name, self.run, self.prepare = name, run, prepare
        self.steps_per_call = steps_per_call
        self.step = 0

    def block(self, n: int) -> float:
        """Seconds for ``n`` consecutive updates."""
        if self.prepare is not None:
            self.prepare(n)
        tick = CLOCK.now()
        for _ in range(n):
            self.run(self.step)
            self.step += 1
        return CLOCK.now() - tick


def alternate(
    cases: Sequence[Case], *, warmup: int, updates: int, rounds: int
) -> dict[str, list[float]]:
    """Gradient steps/s of every case per round (``updates`` calls per block); the case order
    rotates from round to round."""
    for case in cases:
        case.block(warmup)
    rates: dict[str, list[float]] = {c.name: [] for c in cases}
    for r in range(rounds):
        order = list(cases[r % len(cases) :]) + list(cases[: r % len(cases)])
        for case in order:
            rates[case.name].append(updates * case.steps_per_call / case.block(updates))
        logger.debug("round %d: %s", r, {k: round(v[-1], 2) for k, v in rates.items()})
    return rates


def ratio(rates: dict[str, list[float]], num: str, den: str) -> float:
    """Median over rounds of the within-round ratio ``num / den`` of update rates."""
    return statistics.median(a / b for a, b in zip(rates[num], rates[den], strict=True))


def plain_case(name: str, sizes: Sizes, spec: PlainSpec, seed: int = 0) -> Case:
    torch.manual_seed(seed)
    sac = PlainSAC.build(sizes, spec)
    batch = random_batch(sizes, seed)
    return Case(name, lambda step: sac_update(sac, batch, step))


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


def section_plain(sizes: Sizes, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Loop vs batched ensemble, actor every 1 and 2 steps: per E of ``--ensemble``, the four
    cases alternate in one run, so every ratio within an E is a same-round ratio."""
    rows = []
    for E in args.ensemble:
        cases = [
            plain_case(
                f"{kind}/{freq}",
                sizes,
                PlainSpec(
                    ensemble=E,
                    subset=min(2, E),
                    batched=kind == "batched",
                    actor_update_freq=freq,
                ),
            )
            for freq in (1, 2)
            for kind in ("loop", "batched")
        ]
        rates = alternate(cases, warmup=args.warmup, updates=args.updates, rounds=args.rounds)
        for freq in (1, 2):
            for kind in ("loop", "batched"):
                name = f"{kind}/{freq}"
                rows.append(
                    {
                        "critics": kind,
                        "E": E,
                        "actor_update_freq": freq,
                        "updates_per_s": statistics.median(rates[name]),
                        "rounds": rates[name],
                        "batched_over_loop": ratio(rates, f"batched/{freq}", f"loop/{freq}"),
                        "over_actor_every_step": ratio(rates, name, f"{kind}/1"),
                    }
                )
    logger.info("")
    logger.info(
        "plain SAC/RLPD update: obs %d, act %d, batch %d, hidden %s, LayerNorm critics, 1 thread",
        sizes.obs,
        sizes.act,
        sizes.batch,
        list(sizes.hidden),
    )
    logger.info(
        "%-8s %3s %12s %10s %10s %13s %12s",
        "critics",
        "E",
        "actor every",
        "updates/s",
        "ms/update",
        "batched/loop",
        "/ every 1",
    )
    for row in rows:
        logger.info(
            "%-8s %3d %12d %10.2f %10.1f %13s %12.3f",
            row["critics"],
            row["E"],
            row["actor_update_freq"],
            row["updates_per_s"],
            1000 / row["updates_per_s"],
            f"{row['batched_over_loop']:.3f}" if row["critics"] == "batched" else "",
            row["over_actor_every_step"],
        )
    return rows


SPEEDUPS: dict[str, dict[str, Any]] = {
    "adam foreach": {"adam": "foreach"},
    "adam fused": {"adam": "fused"},
    "polyak lerp": {"polyak": "lerp"},
    "fused + lerp": {"adam": "fused", "polyak": "lerp"},
}


def section_speedups(sizes: Sizes, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Each cheap change as a ratio to the plain default, loop and batched, E = max(--ensemble)."""
    E = max(args.ensemble)
    rows = []
    for batched in (False, True):
        base = PlainSpec(ensemble=E, subset=min(2, E), batched=batched)
        cases = [plain_case("default", sizes, base)]
        cases += [
            plain_case(name, sizes, dataclasses.replace(base, **change))
            for name, change in SPEEDUPS.items()
        ]
        rates = alternate(cases, warmup=args.warmup, updates=args.updates, rounds=args.rounds)
        for case in cases:
            rows.append(
                {
                    "critics": "batched" if batched else "loop",
                    "E": E,
                    "change": case.name,
                    "updates_per_s": statistics.median(rates[case.name]),
                    "ratio_to_default": ratio(rates, case.name, "default"),
                }
            )
    if args.compile_timeout > 0:
        rows.append(compile_probe(sizes, E, args))
    logger.info("")
    logger.info(
        "cheap speedups of the plain update, E = %d, actor every step (ratio to default, same run)",
        E,
    )
    logger.info("%-8s %-16s %10s %8s", "critics", "change", "updates/s", "ratio")
    for row in rows:
        if "error" in row:
            logger.info("%-8s %-16s %s", row["critics"], row["change"], row["error"])
            continue
        logger.info(
            "%-8s %-16s %10.2f %8.3f",
            row["critics"],
            row["change"],
            row["updates_per_s"],
            row["ratio_to_default"],
        )
    return rows


def compile_probe(sizes: Sizes, E: int, args: argparse.Namespace) -> dict[str, Any]:
    """``torch.compile`` of the whole batched update vs eager, in a subprocess with a time limit."""
    command = [
        sys.executable,
        __file__,
        "--compile-probe",
        "--ensemble",
        str(E),
        "--updates",
        str(args.updates),
        "--warmup",
        str(args.warmup),
        "--rounds",
        str(args.rounds),
        "--clock",
        args.clock,
        "--obs-dim",
        str(sizes.obs),
        "--act-dim",
        str(sizes.act),
        "--batch",
        str(sizes.batch),
        "--hidden",
        *map(str, sizes.hidden),
    ]
    row: dict[str, Any] = {"critics": "batched", "E": E, "change": "torch.compile"}
    tick = time.perf_counter()
    try:
        done = subprocess.run(
            command, capture_output=True, text=True, timeout=args.compile_timeout, check=False
        )
    except subprocess.TimeoutExpired:
        row["error"] = f"no result within {args.compile_timeout} s (compile + timing)"
        return row
    row["wall_s"] = time.perf_counter() - tick
    last = done.stdout.strip().splitlines()[-1:] if done.stdout.strip() else []
    if done.returncode != 0 or not last:
        tail = done.stderr.strip().splitlines()[-1:] or ["no output"]
        row["error"] = f"failed (exit {done.returncode}): {tail[0][:160]}"
        return row
    row.update(json.loads(last[0]))
    return row


def run_compile_probe(sizes: Sizes, args: argparse.Namespace) -> None:
    """Child of :func:`compile_probe`: prints one JSON line {updates_per_s, ratio_to_default}."""
    E = max(args.ensemble)
    spec = PlainSpec(ensemble=E, subset=min(2, E), batched=True)
    eager = plain_case("default", sizes, spec)
    torch.manual_seed(0)
    sac = PlainSAC.build(sizes, spec)
    batch = random_batch(sizes)
    compiled_update = torch.compile(sac_update)
    tick = time.perf_counter()
    for step in range(2):  # both actor branches are traced here
        compiled_update(sac, batch, step)
    compile_s = time.perf_counter() - tick
    compiled = Case("compiled", lambda step: compiled_update(sac, batch, step))
    rates = alternate(
        [eager, compiled], warmup=args.warmup, updates=args.updates, rounds=args.rounds
    )
    print(
        json.dumps(
            {
                "updates_per_s": statistics.median(rates["compiled"]),
                "ratio_to_default": ratio(rates, "compiled", "default"),
                "compile_s": compile_s,
            }
        )
    )


# --------------------------------------------------------------------------------------------
# RLlib learners
# --------------------------------------------------------------------------------------------


def stock_semantics(spec: PlainSpec) -> PlainSpec:
    """RLlib's continuous SAC loss: twin-Q min target with entropy backup, Huber critic loss,
    actor on min(Q1, Q2), actor and α every step."""
    return dataclasses.replace(
        spec,
        subset=spec.ensemble,
        backup_entropy=True,
        critic_loss="huber",
        actor_q="min",
        actor_update_freq=1,
    )


@dataclasses.dataclass
class RLlibLearner:
    """A built learner group with its local learner and the plain update's settings that
    mirror its loss. All cases share the learner, so :meth:`timesteps` counts its updates
    itself: the env-step count it reports must grow, or DQN's target sync (``timestep −
    last_update ≥ target_network_update_freq``) would skip the Polyak step."""

    name: str
    group: Any
    learner: Any
    plain: PlainSpec
    columns_kwargs: dict[str, Any] | None = None
    updates: int = 0

    def timesteps(self) -> dict[str, Any]:
        """``timesteps`` of the next ``update`` call (one more env step than the last)."""
        from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME

        self.updates += 1
        return {NUM_ENV_STEPS_SAMPLED_LIFETIME: 1000 + self.updates}


def box_spaces(sizes: Sizes) -> tuple[Any, Any]:
    import gymnasium as gym

    return (
        gym.spaces.Box(-np.inf, np.inf, (sizes.obs,), np.float32),
        gym.spaces.Box(-1.0, 1.0, (sizes.act,), np.float32),
    )


def project_config(algo: str, sizes: Sizes, overrides: Sequence[str]) -> Any:
    """Our algorithm config through the project's config path (``load_config`` → builder)."""
    from bidirpen_ray.algorithms.registry import algorithm_builder
    from bidirpen_ray.config import load_config

    exp = load_config(
        None,
        [
            f"algorithm.name={algo}",
            "env.name=PickCube-v1",
            f"algorithm.hidden_sizes=[{','.join(map(str, sizes.hidden))}]",
            f"algorithm.sac.train_batch_size={sizes.batch}",
            "penalty.enabled=true",
            "curriculum.bidirectional=true",
            "tracking.enabled=false",
            *overrides,
        ],
    )
    return algorithm_builder(algo)(exp)


def build_learner(name: str, sizes: Sizes, args: argparse.Namespace, ensemble: int) -> RLlibLearner:
    """The learner named ``name`` on a Box(obs) → Box(act) task, one local learner
    (``ensemble``: BidirRLPD's E; the SAC learners have their twin Q).

    Raises:
        ValueError: unknown ``name``, or the learner cannot be built for Box actions (its error).
    """
    obs_space, act_space = box_spaces(sizes)
    twin = stock_semantics(PlainSpec(ensemble=2, layer_norm=False, batched=False, gamma=0.99))
    if name == "stock_sac":
        from ray.rllib.algorithms.sac import SACConfig

        config = SACConfig().rl_module(
            model_config={
                "fcnet_hiddens": list(sizes.hidden),
                "fcnet_activation": "relu",
                "head_fcnet_hiddens": [],
            }
        )
        config.training(train_batch_size_per_learner=sizes.batch, tau=0.005)
        plain = twin
    elif name == "bidir_sac":
        config = project_config("sac", sizes, args.set)
        plain = twin
    elif name == "bidir_rlpd":
        overrides = [f"algorithm.rlpd.critic_ensemble_size={ensemble}"]
        if args.rlpd_actor_freq is not None:
            overrides.append(f"algorithm.rlpd.actor_update_every={args.rlpd_actor_freq}")
        config = project_config("rlpd", sizes, [*overrides, *args.set])
        freq = int(config.actor_update_every)
        plain = PlainSpec(
            ensemble=config.critic_ensemble_size,
            subset=config.critic_subset_size,
            layer_norm=config.critic_layer_norm,
            batched=True,
            actor_update_freq=freq,
            backup_entropy=bool(getattr(config, "backup_entropy", False)),
            gamma=config.gamma,
        )
    else:
        raise ValueError(f"--learner must be one of {LEARNERS}, got {name!r}")
    config.environment(observation_space=obs_space, action_space=act_space).learners(num_learners=0)
    if args.no_nan_check:
        # RLlib 2.60's TorchLearner.apply_gradients runs no isfinite check at all with this on.
        config.framework(torch_skip_nan_gradients=True)
    group = config.build_learner_group()
    learner = group._learner
    columns_kwargs = None
    if name == "bidir_rlpd":
        from bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd import policy_term_columns

        columns_kwargs = policy_term_columns(
            act_space, learner.penalty, bool(config.policy_penalty)
        )
    return RLlibLearner(name, group, learner, plain, columns_kwargs)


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


def plain_for(rl: RLlibLearner, sizes: Sizes) -> PlainSAC:
    """The plain update on a copy of the learner's own networks (identical sizes)."""
    actor, critics = module_nets(rl.learner)
    return PlainSAC.build(sizes, rl.plain, actor=actor, critics=critics)


def param_counts(rl: RLlibLearner) -> dict[str, int]:
    """Trained parameters per top-level child of the learner's module (targets excluded)."""
    from ray.rllib.core import DEFAULT_MODULE_ID

    module = rl.learner.module[DEFAULT_MODULE_ID]
    return {
        n: sum(p.numel() for p in m.parameters())
        for n, m in module.named_children()
        if not n.startswith("target")
    }


class Feed:
    """A queue of ready inputs for a case: ``prepare(n)`` makes ``n`` (outside the timer),
    ``pop()`` hands out the next."""

    def __init__(self, make: Callable[[], Any]) -> None:
        self.make = make
        self.queue: list[Any] = []

    def prepare(self, n: int) -> None:
        self.queue = [self.make() for _ in range(n)]

    def pop(self) -> Any:
        return self.queue.pop()


class ReplaySource:
    """Random replay data in the two forms our learners are fed, from one random episode whose
    infos carry what the penalty pieces read (direction, p_t, a*_t):

    * ``episodes()``: one-transition episodes from RLlib's uniform ``EpisodeReplayBuffer``, as
      SAC's ``training_step`` hands them to ``LearnerGroup.update(episodes=...)``;
    * ``columns(n)``: ``n`` rows of the episode's transition columns
      (:func:`~bidirpen_ray.algorithms.bidir_rlpd.transition_table.transition_columns`) as a
      numpy ``MultiAgentBatch``, as BidirRLPD's ``training_step`` hands them to
      ``LearnerGroup.update(batch=...)``.
    """

    def __init__(
        self, sizes: Sizes, gamma: float, columns_kwargs: dict[str, Any] | None, seed: int = 0
    ) -> None:
        from ray.rllib.env.single_agent_episode import SingleAgentEpisode
        from ray.rllib.utils.replay_buffers.episode_replay_buffer import EpisodeReplayBuffer

        from bidirpen_ray import info_keys

        obs_space, act_space = box_spaces(sizes)
        rng = np.random.default_rng(seed)
        T = 4 * sizes.batch
        infos = [
            {
                info_keys.IS_REVERSE: bool(rng.random() < 0.5),
                info_keys.STEP_PENALTY: float(rng.random()),
                info_keys.REFERENCE_ACTION: rng.uniform(-1, 1, sizes.act).astype(np.float32),
            }
            for _ in range(T + 1)
        ]
        self.episode = SingleAgentEpisode(
            observations=list(rng.standard_normal((T + 1, sizes.obs)).astype(np.float32)),
            actions=list(rng.uniform(-1, 1, (T, sizes.act)).astype(np.float32)),
            rewards=list(rng.standard_normal(T).astype(np.float32)),
            infos=infos,
            terminated=False,
            len_lookback_buffer=0,
            observation_space=obs_space,
            action_space=act_space,
        )
        self.buffer = EpisodeReplayBuffer(capacity=10 * T)
        self.buffer.add([copy.deepcopy(self.episode)])
        self.table: dict[str, np.ndarray] | None = None
        if columns_kwargs is not None:
            from bidirpen_ray.algorithms.bidir_rlpd.transition_table import transition_columns

            self.table = transition_columns([self.episode], **columns_kwargs)
        self.sizes, self.gamma, self.rng = sizes, gamma, rng

    def episodes(self) -> list[Any]:
        return self.buffer.sample(
            num_items=self.sizes.batch,
            n_step=1,
            gamma=self.gamma,
            sample_episodes=True,
            batch_length_T=0,
            lookback=0,
        )

    def columns(self, rows: int) -> Any:
        from ray.rllib.core import DEFAULT_MODULE_ID
        from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch

        if self.table is None:
            raise ValueError("this learner is fed episodes, not transition columns")
        index = self.rng.integers(0, len(self.table["rewards"]), rows)
        data = {k: v[index] for k, v in self.table.items()}
        return MultiAgentBatch({DEFAULT_MODULE_ID: SampleBatch(data)}, env_steps=rows)


def one_batch(rl: RLlibLearner, source: ReplaySource) -> tuple[Any, Any]:
    """One B-row train batch as the learner's ``update`` sees it, as a torch and a numpy
    ``MultiAgentBatch``: the learner connector's output for episode-fed learners, the transition
    columns for column-fed ones."""
    from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch

    learner = rl.learner
    if rl.columns_kwargs is not None:
        as_numpy = source.columns(source.sizes.batch)
        data = {
            m: {k: torch.from_numpy(np.asarray(v)) for k, v in b.items()}
            for m, b in as_numpy.policy_batches.items()
        }
        as_torch = MultiAgentBatch(
            {m: SampleBatch(d) for m, d in data.items()}, env_steps=source.sizes.batch
        )
        return as_torch, as_numpy
    data = learner._learner_connector(
        rl_module=learner.module,
        batch={},
        episodes=source.episodes(),
        shared_data={},
        metrics=learner.metrics,
    )
    n = source.sizes.batch
    as_torch = MultiAgentBatch({m: SampleBatch(d) for m, d in data.items()}, env_steps=n)
    as_numpy = MultiAgentBatch(
        {m: SampleBatch({k: v.numpy() for k, v in d.items()}) for m, d in data.items()},
        env_steps=n,
    )
    return as_torch, as_numpy


def training_call(rl: RLlibLearner, source: ReplaySource, steps: int) -> Case:
    """The call our training loop makes: ``LearnerGroup.update(episodes=...)`` (SAC family) or
    ``LearnerGroup.update(batch=<steps·B columns>, minibatch_size=B)`` (BidirRLPD), ``steps``
    gradient steps per call for the latter."""
    group, size = rl.group, source.sizes.batch
    if rl.columns_kwargs is None:
        feed = Feed(source.episodes)
        return Case(
            "group.update(episodes)",
            lambda _: group.update(episodes=feed.pop(), timesteps=rl.timesteps()),
            feed.prepare,
        )
    feed = Feed(lambda: source.columns(steps * size))
    return Case(
        f"group.update({steps}xB cols)",
        lambda _: group.update(
            batch=feed.pop(),
            timesteps=rl.timesteps(),
            minibatch_size=size,
            num_epochs=1,
            shuffle_batch_per_epoch=False,
        ),
        feed.prepare,
        steps_per_call=steps,
    )


def rllib_cases(rl: RLlibLearner, sizes: Sizes, steps: int) -> tuple[list[Case], dict[str, Any]]:
    """The plain update and RLlib's layers down to our training path's call."""
    plain = plain_for(rl, sizes)
    batch = random_batch(sizes)
    source = ReplaySource(sizes, rl.plain.gamma, rl.columns_kwargs)
    as_torch, as_numpy = one_batch(rl, source)
    learner = rl.learner
    cases = [
        Case("plain", lambda step: sac_update(plain, batch, step)),
        Case(
            "update(batch=torch)",
            lambda _: learner.update(batch=as_torch, timesteps=rl.timesteps()),
        ),
        Case(
            "update(batch=numpy)",
            lambda _: learner.update(batch=as_numpy, timesteps=rl.timesteps()),
        ),
    ]
    if rl.columns_kwargs is None:
        feed = Feed(source.episodes)
        cases.append(
            Case(
                "update(episodes)",
                lambda _: learner.update(episodes=feed.pop(), timesteps=rl.timesteps()),
                feed.prepare,
            )
        )
    cases.append(training_call(rl, source, steps))
    info = {
        "plain_spec": dataclasses.asdict(rl.plain),
        "source": source,
        "plain": plain,
        "batch": batch,
    }
    return cases, info


#: What the breakdown times: (key, label). Learner methods unless noted; ``forward_train`` is the
#: module's, ``update_target_network`` RLlib's Polyak function (``state_dict`` arithmetic and
#: ``load_state_dict``), ``reduce``/``log`` the learner's ``MetricsLogger`` (``log`` = every
#: ``log_value``/``log_dict`` call, wherever it happens).
PHASES: tuple[tuple[str, str], ...] = (
    ("update", "Learner.update"),
    ("before_gradient_based_update", "before_gradient_based_update"),
    ("_make_batch_if_necessary", "batch: connector pipeline / numpy->torch"),
    ("_update", "in-graph update (_update)"),
    ("_compute_off_policyness", "off-policyness stats"),
    ("forward_train", "forward_train"),
    ("compute_losses", "compute_losses"),
    ("compute_gradients", "compute_gradients (backward passes)"),
    ("postprocess_gradients", "postprocess_gradients"),
    ("apply_gradients", "apply_gradients (isfinite checks + Adam)"),
    ("update_target_network", "Polyak: update_target_network"),
    ("_log_metrics", "Prometheus step counters"),
    ("_log_steps_trained_metrics", "steps-trained metrics"),
    ("after_gradient_based_update", "after_gradient_based_update"),
    ("reduce", "metrics.reduce()"),
    ("log", "metrics.log_value / log_dict"),
)


class PhaseTimer:
    """Inclusive and exclusive seconds and the calls of wrapped callables (attributes of an
    instance or module globals; undone by :meth:`restore`). Exclusive time leaves out the
    time of wrapped calls nested inside, so exclusive times add up to the wrapped total."""

    def __init__(self) -> None:
        self.inclusive: dict[str, float] = defaultdict(float)
        self.exclusive: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[float] = []
        self._undo: list[Callable[[], None]] = []

    def wrap(self, owner: Any, attr: str, key: str | None = None) -> None:
        original = getattr(owner, attr)
        name = key or attr

        def timed(*a: Any, **kw: Any) -> Any:
            self.calls[name] += 1
            self._stack.append(0.0)
            tick = CLOCK.now()
            try:
                return original(*a, **kw)
            finally:
                elapsed = CLOCK.now() - tick
                nested = self._stack.pop()
                self.inclusive[name] += elapsed
                self.exclusive[name] += elapsed - nested
                if self._stack:
                    self._stack[-1] += elapsed

        own = vars(owner)
        had, previous = attr in own, own.get(attr)
        setattr(owner, attr, timed)

        def undo() -> None:
            if had:
                setattr(owner, attr, previous)
            else:
                delattr(owner, attr)

        self._undo.append(undo)

    def restore(self) -> None:
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()


def rllib_breakdown(rl: RLlibLearner, call: Case, updates: int, warmup: int) -> dict[str, Any]:
    """ms per gradient step of our training path's call (``call``), split into :data:`PHASES`.

    Polyak is timed where RLlib's ``update_target_network`` is called from: the module global
    of every class in the learner's MRO that imports it (``DQNLearner``'s); a learner with its
    own Polyak step has it inside the phase that calls it.

    Raises:
        RuntimeError: the target networks did not move (then the timing is of a learner that
            skips its Polyak step, e.g. under a non-increasing env-step count).
    """
    learner = rl.learner
    call.block(warmup)
    timer = PhaseTimer()
    for key, _ in PHASES:
        if key not in ("forward_train", "update_target_network", "reduce", "log"):
            timer.wrap(learner, key)
    timer.wrap(learner.module, "forward_train")
    owners = {sys.modules[c.__module__] for c in type(learner).__mro__}
    for owner in owners:
        if callable(vars(owner).get("update_target_network")):
            timer.wrap(owner, "update_target_network")
    timer.wrap(learner.metrics, "reduce")
    for attr in ("log_value", "log_dict"):
        timer.wrap(learner.metrics, attr, key="log")
    module = learner.module[next(iter(learner.module.keys()))]
    pairs = module.get_target_network_pairs()
    before = [p.detach().clone() for _, target in pairs for p in target.parameters()]
    try:
        total = call.block(updates)
    finally:
        timer.restore()
    after = [p.detach() for _, target in pairs for p in target.parameters()]
    if all(torch.equal(a, b) for a, b in zip(after, before, strict=True)):
        raise RuntimeError(f"the target networks did not move in {updates} update calls")
    steps = updates * call.steps_per_call
    syncs = timer.calls["update_target_network"]

    def per_step(table: dict[str, float]) -> dict[str, float]:
        return {k: 1000 * v / steps for k, v in table.items()}

    return {
        "total": 1000 * total / steps,
        "inclusive": per_step(timer.inclusive),
        "exclusive": per_step(timer.exclusive),
        "target_syncs_per_step": syncs / steps / len(pairs),
        "isfinite": 1000 * isfinite_cost(learner),
        "lerp": 1000 * lerp_cost(learner),
    }


def isfinite_cost(learner: Any, repeats: int = 20) -> float:
    """Seconds of the ``isfinite(grad).all()`` checks ``TorchLearner.apply_gradients`` runs per
    update (once per gradient, then once per parameter of each optimizer before ``step``)."""
    grads = [p.grad for p in learner._params.values() if p.grad is not None]
    tick = CLOCK.now()
    for _ in range(repeats):
        for _ in range(2):
            for g in grads:
                bool(torch.isfinite(g).all())
    return (CLOCK.now() - tick) / repeats


def lerp_cost(learner: Any, repeats: int = 20) -> float:
    """Seconds of the same Polyak step as one ``torch._foreach_lerp_`` over the target pairs."""
    from ray.rllib.core import DEFAULT_MODULE_ID

    module = learner.module[DEFAULT_MODULE_ID]
    pairs = module.get_target_network_pairs()
    main = [p.detach() for m, _ in pairs for p in m.state_dict().values()]
    target = [p.detach().clone() for _, t in pairs for p in t.state_dict().values()]
    tick = CLOCK.now()
    for _ in range(repeats):
        torch._foreach_lerp_(target, main, 0.005)
    return (CLOCK.now() - tick) / repeats


def plain_phases(sac: PlainSAC, batch: Batch, updates: int) -> dict[str, float]:
    """ms per update of each :data:`PHASE` of :func:`sac_update` (continuing ``sac``'s steps)."""
    PHASE.seconds = {}
    try:
        for step in range(updates):
            sac_update(sac, batch, step)
        return {k: 1000 * v / updates for k, v in PHASE.seconds.items()}
    finally:
        PHASE.seconds = None


#: Side-by-side rows: (label, RLlib phase keys (exclusive times), plain phase keys).
SIDE_BY_SIDE: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("batch: connector pipeline / conversion", ("_make_batch_if_necessary",), ()),
    (
        "forward + losses",
        ("_compute_off_policyness", "forward_train", "compute_losses"),
        ("critic target", "critic forward + loss", "actor forward + loss"),
    ),
    ("backward", ("compute_gradients",), ("critic backward", "actor backward")),
    (
        "optimizer steps (RLlib: + isfinite checks)",
        ("postprocess_gradients", "apply_gradients"),
        ("critic adam", "actor adam"),
    ),
    ("temperature α (plain: own fwd/bwd/step)", (), ("alpha",)),
    ("Polyak targets", ("update_target_network",), ("polyak",)),
    (
        "metrics: log calls, reduce, counters",
        (
            "log",
            "reduce",
            "_log_metrics",
            "_log_steps_trained_metrics",
            "before_gradient_based_update",
            "after_gradient_based_update",
        ),
        (),
    ),
    ("rest: Learner.update, _update, iterator", ("update", "_update"), ()),
)


def side_by_side(rllib: dict[str, Any], plain_ms: dict[str, float]) -> list[dict[str, Any]]:
    """The RLlib breakdown (exclusive ms per gradient step) next to the plain update's phases;
    the LearnerGroup row is what no wrapped call covers."""
    exclusive = rllib["exclusive"]
    rows: list[dict[str, Any]] = [
        {
            "phase": label,
            "rllib_ms": sum(exclusive.get(k, 0.0) for k in ours),
            "plain_ms": sum(plain_ms.get(k, 0.0) for k in theirs),
        }
        for label, ours, theirs in SIDE_BY_SIDE
    ]
    named = sum(r["rllib_ms"] for r in rows)
    rows.append(
        {"phase": "LearnerGroup.update itself", "rllib_ms": rllib["total"] - named, "plain_ms": 0.0}
    )
    rows.append({"phase": "total", "rllib_ms": rllib["total"], "plain_ms": sum(plain_ms.values())})
    return rows


def section_rllib(sizes: Sizes, args: argparse.Namespace) -> list[dict[str, Any]]:
    """:func:`rllib_vs_plain` for ``--learner``: once per E of ``--ensemble`` for BidirRLPD,
    once for the twin-Q SAC learners."""
    ensembles = args.ensemble if args.learner == "bidir_rlpd" else [2]
    return [rllib_vs_plain(sizes, args, E) for E in ensembles]


def rllib_vs_plain(sizes: Sizes, args: argparse.Namespace, ensemble: int) -> dict[str, Any]:
    """Our learner (``--learner``) vs the plain update on the same nets; layers and breakdown."""
    rl = build_learner(args.learner, sizes, args, ensemble)
    cases, info = rllib_cases(rl, sizes, args.steps_per_call)
    rates = alternate(cases, warmup=args.warmup, updates=args.updates, rounds=args.rounds)
    rows: list[dict[str, Any]] = [
        {
            "case": c.name,
            "steps_per_s": statistics.median(rates[c.name]),
            "ratio_to_plain": ratio(rates, c.name, "plain"),
        }
        for c in cases
    ]
    breakdown = rllib_breakdown(rl, cases[-1], args.updates, args.warmup)
    plain_ms = plain_phases(info["plain"], info["batch"], args.updates)
    table = side_by_side(breakdown, plain_ms)
    shown = ("ensemble", "subset", "layer_norm", "critic_loss", "actor_q", "backup_entropy")
    logger.info("")
    logger.info(
        "%s (%s) vs the plain update on a copy of its own networks, %s, actor every %d",
        args.learner,
        type(rl.learner).__name__,
        {k: v for k, v in info["plain_spec"].items() if k in shown},
        rl.plain.actor_update_freq,
    )
    logger.info("trained parameters per module part: %s", param_counts(rl))
    logger.info("%-26s %10s %10s %9s", "case", "steps/s", "ms/step", "/ plain")
    for row in rows:
        rate = row["steps_per_s"]
        logger.info(
            "%-26s %10.2f %10.1f %9.3f", row["case"], rate, 1000 / rate, row["ratio_to_plain"]
        )
    logger.info("")
    logger.info(
        "one gradient step of %s, phase by phase (ms, exclusive; instrumented runs of both):",
        cases[-1].name,
    )
    logger.info("%-44s %9s %9s", "phase", "RLlib", "plain")
    for row in table:
        logger.info("%-44s %9.2f %9.2f", row["phase"], row["rllib_ms"], row["plain_ms"])
    logger.info("RLlib calls, inclusive ms per gradient step:")
    for key, label in PHASES:
        if key in breakdown["inclusive"]:
            logger.info("  %-46s %8.2f", label, breakdown["inclusive"][key])
    logger.info(
        "  %-46s %8.2f", "RLlib per-tensor isfinite checks (standalone)", breakdown["isfinite"]
    )
    logger.info("  %-46s %8.2f", "Polyak as one _foreach_lerp_ (standalone)", breakdown["lerp"])
    logger.info(
        "  %-46s %8.2f",
        "RLlib update_target_network calls per step",
        breakdown["target_syncs_per_step"],
    )
    return {
        "learner": args.learner,
        "learner_class": type(rl.learner).__name__,
        "rows": rows,
        "side_by_side_ms": table,
        "rllib_breakdown_ms": breakdown,
        "plain_phases_ms": plain_ms,
        "param_counts": param_counts(rl),
        "plain_spec": info["plain_spec"],
    }


# --------------------------------------------------------------------------------------------
# Profile
# --------------------------------------------------------------------------------------------

OP_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("matmul", ("mm", "addmm", "bmm", "baddbmm", "matmul", "linear")),
    ("layer_norm", ("native_layer_norm", "native_layer_norm_backward", "layer_norm")),
    (
        "copies/alloc/views",
        (
            "copy_", "clone", "cat", "stack", "contiguous", "expand", "transpose", "view",
            "t", "permute", "unsqueeze", "squeeze", "select", "slice", "empty", "empty_like",
            "zeros", "zeros_like", "zero_", "fill_", "to", "_to_copy", "detach", "as_strided",
            "resize_", "reshape", "_unsafe_view", "index", "index_select", "chunk", "split",
        ),
    ),
)  # fmt: skip


def op_group(name: str) -> str:
    """``matmul``, ``layer_norm``, ``copies/alloc/views``, ``elementwise/reductions`` (other aten
    ops) or ``python`` (labels: ``record_function`` ranges, optimizer and autograd wrappers,
    whose self time is the Python between their ops)."""
    if not name.startswith("aten::"):
        return "python"
    base = name.removeprefix("aten::")
    for group, names in OP_GROUPS:
        if base in names:
            return group
    return "elementwise/reductions"


def run_profile(sizes: Sizes, args: argparse.Namespace) -> dict[str, Any]:
    """Top ops by self CPU time of one config (``--profile plain``: batched, E = max(E)).

    ``torch.profiler`` times ops by wall clock, so on a loaded machine the shares are the
    meaningful part; labels (``python`` group) are also listed with their inclusive time.
    """
    from torch.profiler import ProfilerActivity, profile

    if args.profile == "plain":
        E = max(args.ensemble)
        case = plain_case("plain", sizes, PlainSpec(ensemble=E, subset=min(2, E), batched=True))
        title = f"plain batched update, E = {E}, actor every step"
    else:
        rl = build_learner(args.learner, sizes, args, max(args.ensemble))
        source = ReplaySource(sizes, rl.plain.gamma, rl.columns_kwargs)
        case = training_call(rl, source, args.steps_per_call)
        title = f"{args.learner}: {case.name}"
    case.block(args.warmup)
    if case.prepare is not None:
        case.prepare(args.updates)
        case.prepare = None
    with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
        seconds = case.block(args.updates)
    steps = args.updates * case.steps_per_call
    events = prof.key_averages()
    total_self = sum(e.self_cpu_time_total for e in events)
    groups: dict[str, float] = defaultdict(float)
    for e in events:
        groups[op_group(e.key)] += e.self_cpu_time_total
    matmul_flops = sum(e.flops for e in events if op_group(e.key) == "matmul" and e.flops)
    top = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)[: args.top]
    labels = sorted(
        (e for e in events if op_group(e.key) == "python"),
        key=lambda e: e.cpu_time_total,
        reverse=True,
    )[: args.top]
    logger.info("")
    logger.info(
        "profile: %s, %d gradient steps, %.1f ms per step (%s clock, under the profiler)",
        title,
        steps,
        1000 * seconds / steps,
        args.clock,
    )
    logger.info("%-44s %9s %7s %8s", "op (self time)", "ms/step", "share", "calls")
    top_rows = []
    for e in top:
        row = {
            "op": e.key,
            "self_ms_per_step": e.self_cpu_time_total / 1000 / steps,
            "share": e.self_cpu_time_total / total_self,
            "calls_per_step": e.count / steps,
            "group": op_group(e.key),
        }
        top_rows.append(row)
        logger.info(
            "%-44s %9.2f %6.1f%% %8.1f",
            e.key[:44],
            row["self_ms_per_step"],
            100 * row["share"],
            row["calls_per_step"],
        )
    logger.info("by group (self time):")
    for group, us in sorted(groups.items(), key=lambda kv: -kv[1]):
        logger.info(
            "  %-26s %6.1f%%  %8.2f ms/step", group, 100 * us / total_self, us / 1e3 / steps
        )
    logger.info("labelled ranges (inclusive time):")
    label_rows = []
    for e in labels:
        label_rows.append({"label": e.key, "ms_per_step": e.cpu_time_total / 1e3 / steps})
        logger.info("  %-42s %8.2f ms/step", e.key[:42], e.cpu_time_total / 1e3 / steps)
    matmul_us = groups["matmul"]
    gflops = matmul_flops / (matmul_us * 1e-6) / 1e9 if matmul_us else float("nan")
    logger.info(
        "matmul throughput: %.1f GFLOP/s (%.2f GFLOP per step)", gflops, matmul_flops / 1e9 / steps
    )
    return {
        "title": title,
        "top": top_rows,
        "labels": label_rows,
        "groups_share": {g: us / total_self for g, us in groups.items()},
        "matmul_gflops_per_s": gflops,
        "matmul_gflop_per_step": matmul_flops / 1e9 / steps,
        "ms_per_step": 1000 * seconds / steps,
    }


# --------------------------------------------------------------------------------------------
# Self-check and main
# --------------------------------------------------------------------------------------------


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


def cpu_model() -> str:
    """The processor's model name (``/proc/cpuinfo``), else the platform's machine type."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--section", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    parser.add_argument("--learner", choices=LEARNERS, default="bidir_rlpd")
    parser.add_argument("--ensemble", type=int, nargs="+", default=[2, 10], help="E values")
    parser.add_argument(
        "--rlpd-actor-freq",
        type=int,
        help="bidir_rlpd: actor every k-th update (default: the config's actor_update_every)",
    )
    parser.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides (bidir_*)"
    )
    parser.add_argument("--updates", type=int, default=8, help="updates per timed block")
    parser.add_argument(
        "--steps-per-call",
        type=int,
        default=2,
        help="bidir_rlpd: gradient steps per LearnerGroup.update call (UTD x env steps per "
        "training step; 2 = tune_configs/pickcube_rlpd.yaml's 0.5 x 4 envs)",
    )
    parser.add_argument(
        "--clock", choices=sorted(CLOCKS), default="cpu", help="process CPU time or wall time"
    )
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--obs-dim", type=int, default=42)
    parser.add_argument("--act-dim", type=int, default=8)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
    parser.add_argument(
        "--compile-timeout", type=float, default=300.0, help="seconds; 0 skips torch.compile"
    )
    parser.add_argument(
        "--profile", choices=("plain", "rllib"), help="only profile (see module docstring)"
    )
    parser.add_argument("--top", type=int, default=15, help="--profile: ops to list")
    parser.add_argument(
        "--no-nan-check",
        action="store_true",
        help="build the learner with torch_skip_nan_gradients=True (no isfinite checks)",
    )
    parser.add_argument("--json", metavar="PATH", help="also write every number here")
    parser.add_argument("--compile-probe", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    positive = {
        "--updates": args.updates,
        "--steps-per-call": args.steps_per_call,
        "--rounds": args.rounds,
        "--obs-dim": args.obs_dim,
        "--act-dim": args.act_dim,
        "--batch": args.batch,
    }
    for flag, value in positive.items():
        if value < 1:
            parser.error(f"{flag} must be >= 1, got {value}")
    if args.warmup < 0:
        parser.error(f"--warmup must be >= 0, got {args.warmup}")
    if args.rlpd_actor_freq is not None and args.rlpd_actor_freq < 1:
        parser.error(f"--rlpd-actor-freq must be >= 1, got {args.rlpd_actor_freq}")
    if any(e < 1 for e in args.ensemble) or any(h < 1 for h in args.hidden):
        parser.error("--ensemble and --hidden values must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("ray").setLevel(logging.ERROR)
    torch.set_num_threads(1)
    CLOCK.use(args.clock)
    sizes = Sizes(obs=args.obs_dim, act=args.act_dim, batch=args.batch, hidden=tuple(args.hidden))
    if args.compile_probe:
        run_compile_probe(sizes, args)
        return 0
    self_check(sizes)
    results: dict[str, Any] = {
        "machine": cpu_model(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "sizes": dataclasses.asdict(sizes),
        "args": {k: v for k, v in vars(args).items() if k != "compile_probe"},
    }
    logger.info(
        "%s, torch %s, %d torch thread",
        results["machine"],
        torch.__version__,
        torch.get_num_threads(),
    )
    try:
        if args.profile:
            results["profile"] = run_profile(sizes, args)
        else:
            if "plain" in args.section:
                results["plain"] = section_plain(sizes, args)
            if "speedups" in args.section:
                results["speedups"] = section_speedups(sizes, args)
            if "rllib" in args.section:
                results["rllib"] = section_rllib(sizes, args)
    except ValueError as err:
        logger.error("error: %s", err)
        return 2
    if args.json:
        with open(args.json, "w", encoding="utf-8") as out:
            json.dump(results, out, indent=2, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
