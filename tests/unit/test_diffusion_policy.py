"""Diffusion Policy's parts without Ray (§VI.C; docs/method.md, "Diffusion Policy").

The noise schedule against its closed form, the UNet's denoising loss falling on a fixed batch,
sampled chunks inside the action box, chunked execution and its reset at episode start, the
training windows (padding, short demos), the penalty weights and the auxiliary surrogate, the
settings the module is built from, and a save / restore round trip of the module. The losses'
hand-computed cases: ``test_diffusion_policy_losses.py``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest
import torch

from bidirpen_ray import penalties
from bidirpen_ray.algorithms.diffusion_policy.losses import denoising_loss
from bidirpen_ray.algorithms.diffusion_policy.noise_schedule import NoiseSchedule
from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_learner import (
    noise_prediction_of,
    windows_of,
)
from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module import (
    ACTION_QUEUE,
    DP_SETTINGS_KEY,
    OBS_HISTORY,
    QUEUED,
    SEED_KEY,
    DiffusionPolicyTorchRLModule,
    dp_settings_in,
    ema_decay,
    from_unit_box,
    to_unit_box,
    update_ema,
)
from bidirpen_ray.algorithms.diffusion_policy.windows import (
    ACTIONS,
    HAS_REFERENCE,
    IS_DEMO,
    OBS,
    REFERENCE_ACTIONS,
    WEIGHTS,
    Horizons,
    episode_weight,
    episode_windows,
)
from bidirpen_ray.config.schema import DiffusionPolicySettings

OBS_DIM, ACT_DIM = 5, 3
ACTION_BOX = gym.spaces.Box(
    low=np.array([-1.0, -0.5, 0.0], np.float32), high=np.array([1.0, 0.5, 2.0], np.float32)
)


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """One intra-op thread: on a 2-core machine with anything else running, two OpenMP threads
    make these small convolutions ~25x slower (measured: 1.6 s vs 0.066 s per step)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


#: A small UNet and short schedule (the schema's defaults elsewhere).
SMALL = {
    "obs_horizon": 2,
    "action_horizon": 4,
    "prediction_horizon": 8,
    "num_diffusion_steps": 20,
    "num_inference_steps": 5,
    "down_dims": [16, 32],
    "step_embed_dim": 16,
    "kernel_size": 3,
    "n_groups": 4,
}


def make_module(**overrides: object) -> DiffusionPolicyTorchRLModule:
    torch.manual_seed(0)
    return DiffusionPolicyTorchRLModule(
        observation_space=gym.spaces.Box(-10, 10, (OBS_DIM,), np.float32),
        action_space=ACTION_BOX,
        model_config={
            DP_SETTINGS_KEY: DiffusionPolicySettings.model_validate({**SMALL, **overrides}),
            SEED_KEY: 0,
        },
    )


def batched_initial_state(module: DiffusionPolicyTorchRLModule, n: int) -> dict[str, torch.Tensor]:
    return {k: v[None].expand(n, *v.shape).clone() for k, v in module.get_initial_state().items()}


# -- noise schedule ---------------------------------------------------------------------------
def test_squared_cosine_alpha_bar_matches_its_closed_form() -> None:
    """ᾱ_t = f(t + 1) / f(0) with f(s) = cos²((s/T + 0.008)/1.008 · π/2), where β is uncapped."""
    steps = 100
    schedule = NoiseSchedule(steps)

    def f(s: float) -> float:
        return math.cos((s / steps + 0.008) / 1.008 * math.pi / 2) ** 2

    for t in range(steps - 1):
        assert schedule.alphas_cumprod[t].item() == pytest.approx(f(t + 1) / f(0), rel=1e-9)
    assert schedule.betas.max().item() == pytest.approx(0.999)  # the cap binds at the end only
    assert bool((schedule.betas[:-1] < 0.999).all())
    assert bool((schedule.alphas_cumprod[1:] < schedule.alphas_cumprod[:-1]).all())


def test_add_noise_has_the_forward_process_mean_and_variance() -> None:
    """Q(x_t | x_0) = N(√ᾱ_t x_0, (1 − ᾱ_t) I), estimated from 20 000 draws."""
    schedule = NoiseSchedule(100)
    torch.manual_seed(1)
    x0 = torch.full((20_000, 1), 0.7)
    for t in (0, 30, 70, 99):
        ts = torch.full((len(x0),), t)
        x_t = schedule.add_noise(x0, torch.randn_like(x0), ts)
        abar = schedule.alphas_cumprod[t].item()
        assert x_t.mean().item() == pytest.approx(math.sqrt(abar) * 0.7, abs=0.02)
        assert x_t.var().item() == pytest.approx(1 - abar, abs=0.03 * max(1 - abar, 0.01) + 1e-4)
        recovered = schedule.predict_x0(x_t, (x_t - math.sqrt(abar) * x0) / math.sqrt(1 - abar), ts)
        assert torch.allclose(recovered, x0, atol=1e-3)


def test_ddim_timesteps_are_evenly_spaced_and_descending() -> None:
    schedule = NoiseSchedule(100)
    assert schedule.ddim_timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert schedule.ddim_timesteps(1) == [0]
    with pytest.raises(ValueError, match="num_inference_steps"):
        schedule.ddim_timesteps(0)


def test_ddim_with_the_exact_noise_recovers_a_known_chunk() -> None:
    """With ε̂ the true noise of a fixed x_0 (an oracle), DDIM lands on that x_0."""
    schedule = NoiseSchedule(100)
    target = torch.tensor([[[0.3, -0.6]]]).expand(1, 4, 2)

    def oracle(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        abar = schedule.alphas_cumprod.to(torch.float32)[t].reshape(-1, 1, 1)
        return (x - abar.sqrt() * target) / (1 - abar).sqrt()

    out = schedule.ddim_sample(oracle, (1, 4, 2), 10, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(out, target, atol=1e-4)


# -- network and loss ---------------------------------------------------------------------------
def random_batch(n: int, seed: int) -> dict[str, torch.Tensor]:
    """``n`` windows of random observations and chunks, weight 1, no a*."""
    g = torch.Generator().manual_seed(seed)
    return {
        OBS: torch.randn(n, 2, OBS_DIM, generator=g),
        ACTIONS: torch.rand(n, 8, ACT_DIM, generator=g) * 0.8 - 0.4,
        REFERENCE_ACTIONS: torch.zeros(n, 8, ACT_DIM),
        HAS_REFERENCE: torch.zeros(n),
        WEIGHTS: torch.ones(n),
        IS_DEMO: torch.ones(n),
    }


def test_denoising_loss_falls_on_a_fixed_batch() -> None:
    module = make_module()
    torch.manual_seed(2)
    batch = random_batch(32, seed=2)
    optimizer = torch.optim.Adam(module.noise_net.parameters(), lr=3e-3)
    losses = []
    for _ in range(150):
        loss = denoising_loss(noise_prediction_of(module._forward_train(batch)), windows_of(batch))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    first, last = np.mean(losses[:15]), np.mean(losses[-15:])
    assert first > 0.5  # ε ~ N(0, 1): an untrained net is near 1
    assert last < 0.5 * first, (first, last)


def test_forward_train_noises_the_batch_chunks_as_the_forward_process() -> None:
    """x_t = √ᾱ_t x_0 + √(1 − ᾱ_t) ε for the drawn t and ε, x_0 the normalised chunk."""
    module = make_module()
    batch = random_batch(6, seed=3)
    prediction = noise_prediction_of(module._forward_train(batch))
    x0 = module.normalized_actions(batch[ACTIONS])
    abar = module.schedule.alphas_cumprod.to(torch.float32)[prediction.diffusion_t][:, None, None]
    expected = abar.sqrt() * x0 + (1 - abar).sqrt() * prediction.noise
    assert torch.allclose(prediction.noisy_actions, expected, atol=1e-6)
    assert prediction.noise_pred.shape == prediction.noise.shape == x0.shape


def test_penalty_weights_follow_the_episode_penalty() -> None:
    # exp(−ρ · P_total / T): ρ = 0.5, p = [1, 2, 3] over T = 3 steps -> exp(−1)
    assert episode_weight(np.array([1.0, 2.0, 3.0]), rho=0.5) == pytest.approx(math.exp(-1.0))
    assert episode_weight(np.zeros(4), rho=0.5) == 1.0


def surrogate(chunk: torch.Tensor, reference: torch.Tensor, temperature: float) -> torch.Tensor:
    return penalties.smooth_unused_action_off_reference_continuous(
        chunk, reference, c_unused=1.0, tol=0.1, temperature=temperature
    )


def test_auxiliary_term_gradient_points_toward_the_reference_action() -> None:
    reference = torch.tensor([[[0.2, -0.1, 1.0]]]).expand(1, 4, 3).clone()
    chunk = (reference + torch.tensor([0.15, -0.12, 0.05])).requires_grad_(True)
    surrogate(chunk, reference, 0.05).sum().backward()
    assert chunk.grad is not None
    toward = reference - chunk.detach()
    assert float((-chunk.grad * toward).sum()) > 0  # a descent step moves towards a*
    before = (chunk - reference).abs().amax().item()
    stepped = chunk.detach() - 0.01 * chunk.grad
    assert (stepped - reference).abs().amax().item() < before


def test_auxiliary_surrogate_tends_to_the_penalty_cores_indicator() -> None:
    """σ((‖a − a*‖_∞ − tol)/κ) → 1(‖a − a*‖_∞ > tol) as κ → 0, on steps off the box edge."""
    rng = np.random.default_rng(4)
    actions = rng.uniform(-1, 1, (8, 16, 3))
    reference = actions + rng.choice([-1, 1], actions.shape) * rng.uniform(0, 0.3, actions.shape)
    distance = np.abs(actions - reference).max(axis=-1)
    away = np.abs(distance - 0.1) > 0.01
    indicator = penalties.unused_action_off_reference_continuous(
        actions, reference, c_unused=1.0, tol=0.1
    )
    # |d − tol| > 0.01 = 100 κ: σ is within e^−100 of 0 or 1 there
    smooth = penalties.smooth_unused_action_off_reference_continuous(
        actions, reference, c_unused=1.0, tol=0.1, temperature=1e-4
    )
    assert np.abs(smooth - indicator)[away].max() < 1e-12
    assert 0.0 < float(indicator.mean()) < 1.0  # both sides of the box are represented


# -- acting ---------------------------------------------------------------------------------
def test_sampled_chunks_lie_in_the_action_space_and_span_the_demo_limits() -> None:
    """Untrained, the net's chunks spread over the demos' action limits (narrower than the
    box here) and stay inside them, so inside the box."""
    module = make_module()
    demo_low = np.array([-0.5, -0.2, 0.5], np.float32)
    demo_high = np.array([0.5, 0.4, 1.5], np.float32)
    module.set_normalizer(np.full(OBS_DIM, -2.0), np.full(OBS_DIM, 2.0), demo_low, demo_high)
    torch.manual_seed(3)
    chunks = module.sample_chunks(torch.randn(64, 2, OBS_DIM) * 3)
    assert chunks.shape == (64, 8, ACT_DIM)
    flat = chunks.reshape(-1, ACT_DIM).numpy()
    assert bool(((flat >= demo_low) & (flat <= demo_high)).all())
    assert all(ACTION_BOX.contains(a) for a in flat)
    spread = (flat.max(0) - flat.min(0)) / (demo_high - demo_low)
    assert bool((spread > 0.5).all()), spread  # not collapsed onto one value


def test_chunked_execution_queues_action_horizon_actions_and_resets_at_episode_start() -> None:
    module = make_module()
    calls: list[int] = []
    original = module.sample_chunks

    def counting(history: torch.Tensor) -> torch.Tensor:
        calls.append(len(history))
        return original(history)

    module.sample_chunks = counting  # type: ignore[method-assign]
    state = batched_initial_state(module, 1)
    obs = [torch.full((1, OBS_DIM), float(k)) for k in range(10)]
    action, state = module.act(obs[0], state)
    # first step: the history is the first observation twice, a chunk is sampled
    assert torch.equal(state[OBS_HISTORY][0], obs[0][0].expand(2, OBS_DIM))
    assert calls == [1]
    assert int(state[QUEUED]) == 3
    assert torch.equal(action[0], state[ACTION_QUEUE][0, 0])
    queue = state[ACTION_QUEUE].clone()
    for k in range(1, 4):
        action, state = module.act(obs[k], state)
        assert torch.equal(action[0], queue[0, k])
    assert calls == [1]  # four actions from one chunk (T_a = 4)
    assert torch.equal(state[OBS_HISTORY][0], torch.stack([obs[2][0], obs[3][0]]))
    action, state = module.act(obs[4], state)
    assert calls == [1, 1]  # the queue ran out: a new chunk
    # a new episode: the initial state again -> a fresh history and a new chunk at once
    fresh = batched_initial_state(module, 1)
    _, state = module.act(obs[9], fresh)
    assert calls == [1, 1, 1]
    assert torch.equal(state[OBS_HISTORY][0], obs[9][0].expand(2, OBS_DIM))


def test_act_handles_envs_at_different_points_of_their_chunks() -> None:
    module = make_module()
    state = batched_initial_state(module, 2)
    obs = torch.zeros(2, OBS_DIM)
    _, state = module.act(obs, state)
    _, state = module.act(obs, state)
    reset = batched_initial_state(module, 1)
    state = {k: torch.cat([state[k][:1], reset[k]]) for k in state}  # env 1 starts over
    _, state = module.act(obs, state)
    assert state[QUEUED].tolist() == [1.0, 3.0]


def test_normalisation_round_trip_and_constant_dimensions() -> None:
    low, high = torch.tensor([0.0, 1.0, -2.0]), torch.tensor([2.0, 1.0, 2.0])
    x = torch.tensor([[0.5, 1.0, 0.0]])
    unit = to_unit_box(x, low, high)
    assert unit.tolist() == [[-0.5, 0.0, 0.0]]
    assert torch.allclose(from_unit_box(unit, low, high), x)


def test_ema_decay_warms_up_and_update_moves_towards_the_online_net() -> None:
    assert ema_decay(0, power=0.75) == 0.0
    assert ema_decay(1, power=0.75) == pytest.approx(1 - 2**-0.75)
    assert ema_decay(1, power=0.5) == pytest.approx(1 - 2**-0.5)
    assert ema_decay(10**9, power=0.75) == 0.9999
    online, ema = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = ema.weight.detach().clone()
    update_ema(ema, online, 0.9)
    assert torch.allclose(ema.weight, 0.9 * before + 0.1 * online.weight.detach())


def test_module_state_round_trip_keeps_weights_ema_and_normalizer() -> None:
    module = make_module()
    module.set_normalizer(np.zeros(OBS_DIM), np.ones(OBS_DIM), ACTION_BOX.low, ACTION_BOX.high)
    with torch.no_grad():
        for p in module.noise_net.parameters():
            p.add_(0.01)
    module.ema_updates += 7
    other = make_module()
    other.set_state(module.get_state())
    assert int(other.ema_updates) == 7
    assert torch.equal(other.obs_high, module.obs_high)
    for a, b in zip(module.state_dict().values(), other.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    history = torch.randn(3, 2, OBS_DIM)
    module._sampler.manual_seed(5)
    other._sampler.manual_seed(5)
    assert torch.equal(module.sample_chunks(history), other.sample_chunks(history))


# -- windows ----------------------------------------------------------------------------------
def test_windows_pad_the_history_with_the_first_obs_and_delta_chunks_with_no_motion() -> None:
    horizons = Horizons(obs=2, action=4, prediction=8)
    length = 10
    obs = np.arange(length + 1, dtype=np.float32)[:, None].repeat(2, axis=1)
    actions = np.stack([np.full(3, k + 1.0, np.float32) for k in range(length)])
    w = episode_windows(obs, actions, horizons, weight=0.5, control_mode="pd_ee_delta_pos")
    starts = list(range(-1, length - 8 + 4))
    assert len(w[OBS]) == len(starts)
    assert w[OBS][0, :, 0].tolist() == [0.0, 0.0]  # start −1: obs[0] repeated
    assert w[ACTIONS][0, 0].tolist() == [1.0, 1.0, 1.0]  # actions[0] repeated before the start
    last = w[ACTIONS][-1]  # start 5: steps 5..12, 10..12 past the end
    assert last[4].tolist() == [10.0, 10.0, 10.0]
    assert last[5].tolist() == [0.0, 0.0, 10.0]  # zero arm motion, the gripper's last command
    assert set(w[WEIGHTS].tolist()) == {0.5}
    assert set(w[HAS_REFERENCE].tolist()) == {0.0}
    absolute = episode_windows(obs, actions, horizons, control_mode="pd_joint_pos")
    assert absolute[ACTIONS][-1, 5].tolist() == [10.0, 10.0, 10.0]


def test_a_demo_shorter_than_the_prediction_horizon_is_padded() -> None:
    horizons = Horizons(obs=2, action=8, prediction=16)
    actions = np.ones((3, 2), np.float32)
    reference = np.full((3, 2), 0.5, np.float32)
    w = episode_windows(np.zeros((4, 5)), actions, horizons, reference_actions=reference)
    assert w[ACTIONS].shape[1:] == (16, 2)
    assert len(w[ACTIONS]) == 2  # starts −1 and 0
    assert bool((w[REFERENCE_ACTIONS] == 0.5).all())
    assert set(w[HAS_REFERENCE].tolist()) == {1.0}


def test_the_schema_refuses_horizons_the_windows_cannot_cut() -> None:
    with pytest.raises(ValueError, match="greater than 0"):
        DiffusionPolicySettings(action_horizon=0)
    with pytest.raises(ValueError, match="must not exceed"):
        DiffusionPolicySettings(obs_horizon=2, action_horizon=16, prediction_horizon=16)


# -- settings ---------------------------------------------------------------------------------
def test_the_module_is_built_from_the_dp_settings_it_is_handed() -> None:
    module = make_module(num_inference_steps=3, down_dims=[8, 16, 32], n_groups=8)
    assert module.horizons == Horizons(obs=2, action=4, prediction=8)
    assert module.num_inference_steps == 3
    assert module.schedule.num_steps == 20
    assert module.sample_chunks(torch.zeros(1, 2, OBS_DIM)).shape == (1, 8, ACT_DIM)


def test_a_module_without_dp_settings_says_what_is_missing() -> None:
    with pytest.raises(ValueError, match=r"algorithm\.dp"):
        dp_settings_in({SEED_KEY: 0})
    with pytest.raises(TypeError, match="DiffusionPolicySettings"):
        dp_settings_in({DP_SETTINGS_KEY: dict(SMALL)})
