"""TD-MPC2's losses (§VI.D; docs/method.md, "TD-MPC2") on hand-computed cases.

A stub world model of one latent dim whose parts are closed forms (``h(s) = s``,
``d(z, a) = z + a``, a squared error standing in for the two-hot cross-entropy, constant target
Q heads) turns :func:`world_model_loss` and :func:`policy_prior_loss` into arithmetic worked out
in the comments: the ρ^t weights over the horizon, the TD targets, the division by H, the loss
weights, each direction's heads on their own episodes, and the policy prior's Q scale and
entropy bonus; and how each moves when one input changes.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import cast

import pytest
import torch

from bidirpen_ray.algorithms.tdmpc2.losses import (
    LossCoefficients,
    RunningScale,
    SubTrajectories,
    policy_prior_loss,
    rho_weights,
    world_model_loss,
)
from bidirpen_ray.algorithms.tdmpc2.world_model import PolicySample, WorldModel
from bidirpen_ray.config.schema import TDMPC2Settings

#: Hansen et al.'s weights (20, 0.1, 0.1), ρ = 0.5, and γ = 0.5 to keep the targets round.
COEFFICIENTS = LossCoefficients.of(TDMPC2Settings(), discount=0.5)


class SquaredError:
    """Stands in for the two-hot cross-entropy: ``(logits − target)²``, ``[..., 1]``."""

    def cross_entropy(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return (logits - target) ** 2


class StubModel:
    """``h(s) = s``, ``d(z, a) = z + a``, ``R(z, a) = z``; Q head i of every direction is
    ``(i + 1) · z``; π(z) = 0; the target Q of direction d is ``bootstrap[d]``; Q_C for the
    policy prior is ``q_scale · z``, and the prior's log-probability is ``log_prob``."""

    def __init__(
        self,
        num_q: int = 2,
        bootstrap: tuple[float, ...] = (2.0,),
        log_prob: float = -1.0,
        q_scale: float = 1.0,
    ) -> None:
        self.sizes = SimpleNamespace(num_directions=len(bootstrap), num_q=num_q)
        self.two_hot = SquaredError()
        self.q_heads = torch.nn.Linear(1, 1)
        self.bootstrap = bootstrap
        self.log_prob = log_prob
        self.q_scale = q_scale

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        return obs

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return z + a

    def reward_logits(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return z

    def q_logits(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        heads = torch.stack([(i + 1) * z for i in range(self.sizes.num_q)])
        return heads.expand(len(self.bootstrap), *heads.shape)

    def pi(self, z: torch.Tensor) -> PolicySample:
        zero = torch.zeros_like(z)
        return PolicySample(zero, torch.full_like(z, self.log_prob), zero)

    def direction_q(
        self, z: torch.Tensor, a: torch.Tensor, reduce: str = "min", target: bool = False
    ) -> torch.Tensor:
        assert target  # the TD targets bootstrap from the target heads
        return torch.stack([torch.full_like(z, b) for b in self.bootstrap])

    def q_value(
        self, z: torch.Tensor, a: torch.Tensor, alpha: float = 1.0, reduce: str = "avg"
    ) -> torch.Tensor:
        return self.q_scale * z


def as_model(stub: StubModel) -> WorldModel:
    return cast(WorldModel, stub)


def column(*values: float) -> torch.Tensor:
    """``[H, B = 1, 1]`` (or ``[H + 1, 1, 1]``) from the per-step values."""
    return torch.tensor(values, dtype=torch.float64).reshape(-1, 1, 1)


#: H = 2, one sub-trajectory: s = 1, 2, 4; a = 0.5, 1; r' = 1, 0; the episode ends at step 1.
HAND = SubTrajectories(
    obs=column(1.0, 2.0, 4.0),
    actions=column(0.5, 1.0),
    rewards=column(1.0, 0.0),
    terminated=column(0.0, 1.0),
)


def test_rho_weights_decay_geometrically() -> None:
    assert rho_weights(3, 0.5, torch.zeros(1)).tolist() == [1.0, 0.5, 0.25]


def test_world_model_loss_by_hand() -> None:
    loss = world_model_loss(as_model(StubModel()), HAND, COEFFICIENTS)
    # z_0 = 1, z_1 = 1.5, z_2 = 2.5 against h(s_1) = 2, h(s_2) = 4:
    # (1 · 0.25 + 0.5 · 2.25) / H = 1.375 / 2
    assert loss.consistency.item() == pytest.approx(0.6875)
    # R(z_t) = z_t = 1, 1.5 against r' = 1, 0: (1 · 0 + 0.5 · 2.25) / 2
    assert loss.reward.item() == pytest.approx(0.5625)
    # targets r' + γ (1 − done) Q̄ = 1 + 0.5 · 2 = 2 and 0 + 0 = 0; head 0 (z) errs 1, 2.25,
    # head 1 (2z) errs 0, 9: heads 1 · 1 + 0.5 · 2.25 = 2.125 and 0 + 0.5 · 9 = 4.5, mean 3.3125
    assert loss.value.item() == pytest.approx(3.3125 / 2)
    # 20 · 0.6875 + 0.1 · 0.5625 + 0.1 · 1.65625
    assert loss.total.item() == pytest.approx(13.971875)
    assert loss.latents.flatten().tolist() == [1.0, 1.5, 2.5]


def test_world_model_loss_follows_termination_and_the_weights() -> None:
    # not terminated at step 1: its target is 0 + 0.5 · 2 = 1; heads err (1.5 − 1)², (3 − 1)²
    # and give 1 + 0.5 · 0.25 = 1.125 and 0 + 0.5 · 4 = 2, mean 1.5625
    open_end = HAND._replace(terminated=column(0.0, 0.0))
    loss = world_model_loss(as_model(StubModel()), open_end, COEFFICIENTS)
    assert loss.value.item() == pytest.approx(1.5625 / 2)
    # the weights scale only the total
    heavy = LossCoefficients.of(TDMPC2Settings(consistency_coef=1.0, value_coef=2.0), 0.5)
    loss = world_model_loss(as_model(StubModel()), HAND, heavy)
    assert loss.consistency.item() == pytest.approx(0.6875)
    assert loss.total.item() == pytest.approx(0.6875 + 0.1 * 0.5625 + 2.0 * 1.65625)


def test_each_direction_s_heads_average_over_their_own_episodes() -> None:
    # H = 1, two sub-trajectories from s_0 = 1 and 3, one head per direction (Q = z); target
    # heads give 2 forward and 4 reverse, so the targets are 0.5 · 2 = 1 and 0.5 · 4 = 2.
    # Forward heads err (1 − 1)², (3 − 1)² = 0, 4; reverse heads (1 − 2)², (3 − 2)² = 1, 1.
    batch = SubTrajectories(
        obs=torch.tensor([[[1.0], [3.0]], [[2.0], [2.0]]], dtype=torch.float64),
        actions=torch.zeros(1, 2, 1, dtype=torch.float64),
        rewards=torch.zeros(1, 2, 1, dtype=torch.float64),
        terminated=torch.zeros(1, 2, 1, dtype=torch.float64),
        direction=torch.tensor([0, 1]),
    )
    model = as_model(StubModel(num_q=1, bootstrap=(2.0, 4.0)))
    # forward episode 0 (0), reverse episode 1 (1): 0 + 1
    assert world_model_loss(model, batch, COEFFICIENTS).value.item() == pytest.approx(1.0)
    # the directions swapped: forward episode 1 (4), reverse episode 0 (1)
    swapped = batch._replace(direction=torch.tensor([1, 0]))
    assert world_model_loss(model, swapped, COEFFICIENTS).value.item() == pytest.approx(5.0)
    # a direction with no episode in the batch adds nothing: forward 0 and 4, mean 2
    forward = batch._replace(direction=torch.tensor([0, 0]))
    assert world_model_loss(model, forward, COEFFICIENTS).value.item() == pytest.approx(2.0)


#: Latents of H + 1 = 2 steps, two sub-trajectories: z_0 = 0, 10 and z_1 = 5, 5.
LATENTS = torch.tensor([[[0.0], [10.0]], [[5.0], [5.0]]])


def test_policy_prior_loss_by_hand() -> None:
    scale = RunningScale(tau=0.5)
    entropy = LossCoefficients.of(TDMPC2Settings(entropy_coef=0.1), discount=0.5)
    loss = policy_prior_loss(as_model(StubModel()), LATENTS, scale, entropy, alpha=1.0)
    # the 5th–95th percentile range of Q(z_0) = 0, 10 is 9.5 − 0.5 = 9; S = 1 + 0.5 (9 − 1) = 5
    assert float(scale.value) == pytest.approx(5.0)
    # per step mean(Q / S + 0.1 · 1): step 0 (0.1 + 2.1) / 2 = 1.1, step 1 1.1; −mean(1 · 1.1,
    # 0.5 · 1.1)
    assert loss.item() == pytest.approx(-0.825)


def test_policy_prior_loss_follows_the_entropy_and_the_q_scale() -> None:
    entropy = LossCoefficients.of(TDMPC2Settings(entropy_coef=0.1), discount=0.5)
    # log π = −2: the bonus doubles to 0.2 per step, −mean(1.2, 0.6)
    wider = as_model(StubModel(log_prob=-2.0))
    loss = policy_prior_loss(wider, LATENTS, RunningScale(tau=0.5), entropy, alpha=1.0)
    assert loss.item() == pytest.approx(-0.9)
    # Q doubled: Q(z_0) = 0, 20 ranges over 19 − 1 = 18, so S = 1 + 0.5 (18 − 1) = 9.5; per step
    # mean(Q / 9.5 + 0.1) over the two sub-trajectories
    scale = RunningScale(tau=0.5)
    doubled = as_model(StubModel(q_scale=2.0))
    loss = policy_prior_loss(doubled, LATENTS, scale, entropy, alpha=1.0)
    assert float(scale.value) == pytest.approx(9.5)
    step_0 = (0.0 / 9.5 + 0.1 + 20.0 / 9.5 + 0.1) / 2
    step_1 = 10.0 / 9.5 + 0.1
    assert loss.item() == pytest.approx(-(step_0 + 0.5 * step_1) / 2)


def test_the_q_scale_never_divides_by_less_than_one() -> None:
    scale = RunningScale(tau=1.0)
    scale.update(torch.tensor([0.0, 0.1]))  # range 0.09
    assert float(scale.value) == pytest.approx(0.09)
    assert scale(torch.tensor([3.0])).item() == 3.0
