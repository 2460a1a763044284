"""TD-MPC2's Ray-free parts (§VI.D): two-hot targets, the world model, its losses and MPPI.

Sizes, planner and loss weights come from ``algorithm.tdmpc2`` (:class:`TDMPC2Settings`, the
schema's defaults unless a test says otherwise)."""

from __future__ import annotations

import pytest
import torch

from bidirpen_ray.algorithms.tdmpc2.losses import (
    LossCoefficients,
    RunningScale,
    SubTrajectories,
    policy_prior_loss,
    world_model_loss,
)
from bidirpen_ray.algorithms.tdmpc2.planner import MPPIConfig, MPPIPlanner, shift_plan
from bidirpen_ray.algorithms.tdmpc2.twohot import TwoHot, symexp, symlog
from bidirpen_ray.algorithms.tdmpc2.world_model import (
    EnsembleLinear,
    PolicySample,
    SimNorm,
    WorldModel,
    WorldModelSizes,
)
from bidirpen_ray.config.schema import TDMPC2Settings

OBS, ACT, H, B = 6, 2, 3, 64
#: The schema's defaults, and its discount γ (``algorithm.gamma``).
DEFAULTS, GAMMA = TDMPC2Settings(), 0.99


# -- two-hot -------------------------------------------------------------------------------------
def test_symlog_symexp_are_inverse() -> None:
    x = torch.linspace(-1000, 1000, 101, dtype=torch.float64)
    assert torch.allclose(symexp(symlog(x)), x)


def test_two_hot_round_trip_inside_the_support_and_clips_outside() -> None:
    two_hot = TwoHot(101, -10, 10)
    x = torch.cat([torch.linspace(-50, 50, 201), torch.tensor([0.0, 1e-3, -7.25])]).double()
    encoded = two_hot.encode(x[:, None])
    assert torch.allclose(encoded.sum(-1), torch.ones_like(x))
    assert int((encoded > 0).sum(-1).max()) <= 2  # two bins at most
    assert torch.allclose(two_hot.decode(encoded.log()).squeeze(-1), x, rtol=1e-9, atol=1e-9)
    top = two_hot.decode(two_hot.encode(torch.tensor([[1e9]], dtype=torch.float64)).log())
    assert torch.allclose(top, symexp(torch.tensor(10.0, dtype=torch.float64)))


def test_two_hot_cross_entropy_is_least_at_the_target() -> None:
    two_hot = TwoHot(101, -10, 10)
    target = torch.tensor([[3.0]])
    at_target = two_hot.cross_entropy(two_hot.encode(target).clamp_min(1e-12).log(), target)
    elsewhere = two_hot.cross_entropy(
        two_hot.encode(torch.tensor([[5.0]])).clamp_min(1e-12).log(), target
    )
    assert float(at_target) < float(elsewhere)


@pytest.mark.parametrize(("bins", "low", "high"), [(1, -10, 10), (101, 1, 1)])
def test_two_hot_refuses_a_degenerate_support(bins: int, low: float, high: float) -> None:
    with pytest.raises(ValueError, match="two-hot"):
        TwoHot(bins, low, high)


# -- the world model -----------------------------------------------------------------------------
def test_simnorm_makes_each_group_a_distribution() -> None:
    out = SimNorm(8)(torch.randn(5, 64))
    groups = out.reshape(5, 8, 8)
    assert torch.allclose(groups.sum(-1), torch.ones(5, 8))
    assert bool((out >= 0).all())


def test_the_ensemble_layer_is_each_member_s_own_linear_layer() -> None:
    layer = EnsembleLinear(5, 7, 3)
    x = torch.randn(4, 7)
    out = layer(x)
    for i in range(5):
        assert torch.allclose(out[i], x @ layer.weight[i] + layer.bias[i], atol=1e-6)


def test_the_drawn_q_heads_alone_give_what_the_whole_ensemble_gives() -> None:
    model = _model(num_directions=2).eval()
    with torch.no_grad():
        model.q_heads.out.weight.normal_()
        za = torch.randn(7, model.sizes.latent_dim + ACT)
        members = torch.tensor([1, 3, 6, 8])
        assert torch.allclose(model.q_heads(za, members), model.q_heads(za)[members], atol=1e-5)


def test_the_schema_refuses_sizes_that_cannot_be_built() -> None:
    with pytest.raises(ValueError, match="multiple of simnorm_dim"):
        TDMPC2Settings(latent_dim=20, simnorm_dim=8)
    with pytest.raises(ValueError, match="num_q"):
        TDMPC2Settings(num_q=1)
    with pytest.raises(ValueError, match="activation"):
        TDMPC2Settings(activation="gelu")  # type: ignore[arg-type]


def test_sizes_take_the_model_fields_of_the_settings() -> None:
    settings = TDMPC2Settings(latent_dim=32, enc_dim=48, mlp_dim=40, num_q=3, activation="mish")
    sizes = WorldModelSizes.of(settings, OBS, ACT, num_directions=2)
    assert (sizes.obs_dim, sizes.action_dim, sizes.num_directions) == (OBS, ACT, 2)
    assert (sizes.latent_dim, sizes.enc_dim, sizes.mlp_dim) == (32, 48, 40)
    assert (sizes.simnorm_dim, sizes.num_q, sizes.num_bins) == (8, 3, settings.num_bins)
    assert sizes.activation == "mish"
    with pytest.raises(ValueError, match="num_directions is 1 or 2"):
        WorldModelSizes.of(settings, OBS, ACT, num_directions=3)


def _model(seed: int = 0, num_directions: int = 1, **settings: object) -> WorldModel:
    torch.manual_seed(seed)
    small = TDMPC2Settings.model_validate(
        {"latent_dim": 32, "enc_dim": 64, "mlp_dim": 64, **settings}
    )
    return WorldModel(WorldModelSizes.of(small, OBS, ACT, num_directions=num_directions))


def _known_system_batch(seed: int = 0) -> SubTrajectories:
    """Sub-trajectories of a fixed linear system with reward −‖s‖² (what the model must fit)."""
    g = torch.Generator().manual_seed(seed)
    a_mat = torch.eye(OBS) * 0.9
    b_mat = torch.randn(ACT, OBS, generator=g) * 0.3
    obs = [torch.randn(B, OBS, generator=g)]
    actions = torch.rand(H, B, ACT, generator=g) * 2 - 1
    rewards = []
    for t in range(H):
        obs.append(obs[-1] @ a_mat + actions[t] @ b_mat)
        rewards.append(-(obs[-1] ** 2).sum(-1, keepdim=True))
    return SubTrajectories(
        torch.stack(obs), actions, torch.stack(rewards), torch.zeros(H, B, 1), None
    )


def test_latent_prediction_and_reward_errors_fall_on_a_fixed_batch() -> None:
    model, batch = _model(), _known_system_batch()
    c = LossCoefficients.of(DEFAULTS, discount=GAMMA)
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)

    def reward_error() -> float:
        with torch.no_grad():
            z = model.encode(batch.obs[0])
            return float((model.reward(z, batch.actions[0]) - batch.rewards[0]).abs().mean())

    def one_step_error() -> float:
        with torch.no_grad():
            predicted = model.next(model.encode(batch.obs[0]), batch.actions[0])
            return float(((predicted - model.encode(batch.obs[1])) ** 2).mean())

    with torch.no_grad():
        first = world_model_loss(model, batch, c)
    before_reward = reward_error()
    for _ in range(300):
        loss = world_model_loss(model, batch, c)
        optimiser.zero_grad()
        loss.total.backward()
        optimiser.step()
        model.soft_update_target(0.01)
    with torch.no_grad():
        last = world_model_loss(model, batch, c)
    assert float(last.reward) < 0.3 * float(first.reward)
    assert reward_error() < 0.3 * before_reward
    assert float(last.value) < float(first.value)
    # The consistency target moves with the encoder; it must still be predicted closely.
    assert one_step_error() < 1e-3
    assert float(last.consistency) < 1e-3


def test_each_direction_s_q_heads_learn_from_their_own_episodes_only() -> None:
    model = _model(num_directions=2)
    batch = _known_system_batch()._replace(direction=torch.zeros(B, dtype=torch.long))
    world_model_loss(model, batch, LossCoefficients.of(DEFAULTS, GAMMA)).total.backward()
    grad = model.q_heads.out.weight.grad  # the only nonzero one at init (zeroed output)
    assert grad is not None
    num_q = model.sizes.num_q
    assert float(grad[:num_q].abs().sum()) > 0  # forward heads: forward episodes
    assert float(grad[num_q:].abs().sum()) == 0  # reverse heads: none in the batch


def test_q_value_mixes_the_directions_by_alpha() -> None:
    model = _model(num_directions=2).eval()
    with torch.no_grad():  # distinct heads: give each direction's output bias its own value
        out = model.q_heads.out
        out.bias[: model.sizes.num_q].fill_(0.0)
        out.bias[: model.sizes.num_q, :, 60].fill_(30.0)  # forward: one bin above 0
        out.bias[model.sizes.num_q :, :, 40].fill_(30.0)  # reverse: one bin below 0
    z, a = model.encode(torch.randn(3, OBS)), torch.zeros(3, ACT)
    forward, reverse = model.direction_q(z, a, reduce="avg")
    mixed = model.q_value(z, a, alpha=0.25)
    assert torch.allclose(mixed, 0.25 * forward + 0.75 * reverse, atol=1e-5)
    assert bool((forward > 0).all())
    assert bool((reverse < 0).all())


def test_soft_update_moves_the_target_by_tau() -> None:
    model = _model()
    with torch.no_grad():
        for p in model.q_heads.parameters():
            p.add_(1.0)
    before = [p.clone() for p in model.target_q_heads.parameters()]
    model.soft_update_target(0.25)
    for b, t, o in zip(
        before, model.target_q_heads.parameters(), model.q_heads.parameters(), strict=True
    ):
        assert torch.allclose(t, 0.75 * b + 0.25 * o)


def test_the_policy_prior_loss_trains_the_policy_and_leaves_the_q_heads() -> None:
    model, c = _model(), LossCoefficients.of(DEFAULTS, discount=GAMMA)
    with torch.no_grad():
        model.q_heads.out.weight.normal_()  # a Q with a slope in the action
    latents = model.encode(torch.randn(H + 1, B, OBS)).detach()
    loss = policy_prior_loss(model, latents, RunningScale(DEFAULTS.tau), c, alpha=1.0)
    loss.backward()
    assert all(p.grad is None for p in model.q_heads.parameters())
    assert any(
        p.grad is not None and float(p.grad.abs().sum()) > 0 for p in model.policy.parameters()
    )
    assert all(p.requires_grad for p in model.q_heads.parameters())


def test_policy_actions_lie_in_the_box_with_finite_log_probs() -> None:
    sample = _model().pi(torch.randn(100, 32).softmax(-1))
    assert bool((sample.action.abs() <= 1).all())
    assert bool(torch.isfinite(sample.log_prob).all())


# -- MPPI ----------------------------------------------------------------------------------------
class QuadraticModel:
    """z' = z + a / 2, R = −‖z' − goal‖², Q = 0, π uniform: the best plan walks to the goal."""

    def __init__(self, goal: torch.Tensor) -> None:
        self.goal = goal

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return z + 0.5 * a

    def reward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return -((self.next(z, a) - self.goal) ** 2).sum(-1, keepdim=True)

    def q_value(
        self, z: torch.Tensor, a: torch.Tensor, alpha: float = 1.0, reduce: str = "avg"
    ) -> torch.Tensor:
        return torch.zeros(*z.shape[:-1], 1)

    def pi(self, z: torch.Tensor, deterministic: bool = False) -> PolicySample:
        a = torch.rand(*z.shape[:-1], ACT) * 2 - 1
        return PolicySample(a, torch.zeros(*z.shape[:-1], 1), a)


def test_mppi_actions_lie_in_bounds_and_its_plan_beats_its_initial_samples() -> None:
    torch.manual_seed(0)
    goal = torch.tensor([1.0, -0.5])
    planner = MPPIPlanner(
        MPPIConfig.of(
            TDMPC2Settings(horizon=3, iterations=6, num_samples=128, num_elites=16, num_pi_trajs=8),
            discount=GAMMA,
        ),
        ACT,
    )
    z = torch.zeros(4, ACT)
    plan = planner.plan(QuadraticModel(goal), z, explore=True, with_value=True)
    assert plan.value is not None
    assert plan.action.shape == (4, ACT)
    assert plan.mean.shape == (4, 3, ACT)
    assert bool((plan.action.abs() <= 1).all())
    assert bool((plan.value > plan.initial_value).all())
    # The plan heads for the goal: its first step moves z along (goal − z).
    assert bool(((plan.mean[:, 0] * goal).sum(-1) > 0).all())


@pytest.mark.parametrize("activation", ["silu", "mish"])
def test_mppi_plans_with_the_world_model_in_bounds(activation: str) -> None:
    model = _model(activation=activation).eval()
    planner = MPPIPlanner(MPPIConfig.of(DEFAULTS, discount=GAMMA), ACT)
    z = model.encode(torch.randn(3, OBS))
    first = planner.plan(model, z, with_value=True)
    second = planner.plan(model, z, warm_start=first.mean, explore=False, with_value=True)
    for plan in (first, second):
        assert bool((plan.action.abs() <= 1).all())
        assert plan.value is not None
        assert bool(torch.isfinite(plan.value).all())
    assert planner.plan(model, z).value is None  # acting skips the extra rollout


def test_the_warm_start_is_the_plan_one_step_on() -> None:
    mean = torch.arange(12.0).reshape(1, 3, 4)
    shifted = shift_plan(mean)
    assert torch.equal(shifted[:, :2], mean[:, 1:])
    assert torch.equal(shifted[:, 2], torch.zeros(1, 4))


def test_the_planner_takes_the_planning_fields_of_the_settings() -> None:
    settings = TDMPC2Settings(horizon=5, iterations=2, num_samples=32, num_elites=4, min_std=0.1)
    config = MPPIConfig.of(settings, discount=0.9)
    assert (config.horizon, config.iterations, config.num_samples) == (5, 2, 32)
    assert (config.num_elites, config.num_pi_trajs) == (4, settings.num_pi_trajs)
    assert (config.temperature, config.min_std, config.max_std) == (0.5, 0.1, 2.0)
    assert config.discount == 0.9


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"horizon": 0}, "horizon must be >= 1"),
        ({"num_samples": 0, "num_elites": 0, "num_pi_trajs": 0}, "num_samples must be >= 1"),
        ({"num_samples": 8, "num_elites": 9, "num_pi_trajs": 0}, "num_elites must lie in"),
        ({"iterations": 0}, "iterations must be >= 1"),
    ],
)
def test_the_schema_refuses_mppi_settings_that_cannot_plan(
    fields: dict[str, int], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        TDMPC2Settings(**fields)
