"""Diffusion Policy's losses (§VI.C; docs/method.md, "Diffusion Policy") on hand-computed cases.

Tiny batches whose values are worked out in the comments: the weighted denoising loss
``Σ w_i e_i / Σ w_i`` (e_i the window's mean squared noise error), the off-reference term
``Σ w_i h_i ᾱ_i mean_k C σ((‖x̂_0,k − a*_k‖_∞ − tol) / κ) / Σ w_i h_i`` on
``x̂_0 = (x_t − √(1 − ᾱ) ε̂) / √ᾱ``, and the total ``L_ε + ρ · ω_unused · L_aux``; and how each
moves when one input changes.
"""

from __future__ import annotations

import math

import pytest
import torch

from bidirpen_ray.algorithms.diffusion_policy.losses import (
    NoisePrediction,
    Windows,
    denoising_loss,
    diffusion_policy_loss,
    off_reference_loss,
    weighted_mean,
)
from bidirpen_ray.specs import PenaltySpec

LN3 = math.log(3.0)
#: C_unused, tol and κ of the off-reference cases: σ(0) = 0.5, σ(ln 3) = 0.75.
C_UNUSED, TOL, KAPPA = 2.0, 0.1, 0.05


def windows(
    weights: list[float],
    reference: torch.Tensor | None = None,
    has_reference: list[float] | None = None,
) -> Windows:
    """Windows of two chunk steps and two action dims; only what the losses read matters."""
    n = len(weights)
    ref = torch.zeros(n, 2, 2, dtype=torch.float64) if reference is None else reference
    return Windows(
        obs=torch.zeros(n, 1, 1, dtype=torch.float64),
        actions=torch.zeros(n, 2, 2, dtype=torch.float64),
        reference_actions=ref,
        has_reference=torch.tensor(has_reference or [1.0] * n, dtype=torch.float64),
        weights=torch.tensor(weights, dtype=torch.float64),
        is_demo=torch.ones(n, dtype=torch.float64),
    )


def prediction(
    noise_pred: torch.Tensor,
    noise: torch.Tensor | None = None,
    noisy: torch.Tensor | None = None,
    t: list[int] | None = None,
) -> NoisePrediction:
    n = len(noise_pred)
    return NoisePrediction(
        noise=torch.zeros_like(noise_pred) if noise is None else noise,
        noise_pred=noise_pred,
        noisy_actions=torch.zeros_like(noise_pred) if noisy is None else noisy,
        diffusion_t=torch.tensor(t or [0] * n),
    )


# -- the denoising loss -------------------------------------------------------------------------
#: ε̂ − ε per window: window 0 all 1 (e_0 = 1), window 1 two 2s and two 0s (e_1 = (4 + 4) / 4 = 2).
ERRORS = torch.tensor([[[1.0, 1.0], [1.0, 1.0]], [[2.0, 0.0], [0.0, 2.0]]], dtype=torch.float64)


def test_denoising_loss_is_the_plain_mean_with_equal_weights() -> None:
    # (e_0 + e_1) / 2 = (1 + 2) / 2
    assert denoising_loss(prediction(ERRORS), windows([1.0, 1.0])).item() == pytest.approx(1.5)
    # the weights' scale cancels
    assert denoising_loss(prediction(ERRORS), windows([0.2, 0.2])).item() == pytest.approx(1.5)


def test_denoising_loss_weights_each_window_by_its_episode_weight() -> None:
    # (1 · 1 + 0.5 · 2) / (1 + 0.5) = 4 / 3
    loss = denoising_loss(prediction(ERRORS), windows([1.0, 0.5]))
    assert loss.item() == pytest.approx(4.0 / 3.0)
    # a window of weight 0 drops out: only e_1 = 2 is left
    assert denoising_loss(prediction(ERRORS), windows([0.0, 1.0])).item() == pytest.approx(2.0)


def test_denoising_loss_measures_the_error_from_the_drawn_noise() -> None:
    noise = torch.full_like(ERRORS, 3.0)
    # the same ε̂ − ε with ε = 3 everywhere: the same 1.5
    shifted = prediction(ERRORS + 3.0, noise=noise)
    assert denoising_loss(shifted, windows([1.0, 1.0])).item() == pytest.approx(1.5)
    # a perfect prediction costs nothing
    assert denoising_loss(prediction(noise, noise=noise), windows([1.0, 1.0])).item() == 0.0


def test_weighted_mean_of_no_weight_is_zero_not_nan() -> None:
    values = torch.tensor([1.0, 2.0], requires_grad=True)
    mean = weighted_mean(values, torch.zeros(2))
    assert mean.item() == 0.0
    mean.backward()
    assert values.grad is not None
    assert torch.equal(values.grad, torch.zeros(2))
    # (3 · 1 + 1 · 2) / 4
    assert weighted_mean(torch.tensor([1.0, 2.0]), torch.tensor([3.0, 1.0])).item() == 1.25


# -- the off-reference term ----------------------------------------------------------------------
class HandSchedule:
    """ᾱ_0 = 0.25, ᾱ_1 = 1 and DDPM's x̂_0 = (x_t − √(1 − ᾱ_t) ε̂) / √ᾱ_t."""

    alphas_cumprod = torch.tensor([0.25, 1.0], dtype=torch.float64)

    def predict_x0(self, x_t: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        abar = self.alphas_cumprod[t].reshape(-1, 1, 1)
        return (x_t - (1 - abar).sqrt() * eps) / abar.sqrt()


class IdentityDecoder:
    """Normalised chunks are already in action units."""

    schedule = HandSchedule()

    def denormalized_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions


#: Window 0 at t = 0 (ᾱ = 0.25) with ε̂ = 0.4 everywhere, x_t = 0.5 x̂_0 + √0.75 · 0.4 so that
#: x̂_0 = [[0.1, 0], [0, −(0.1 + κ ln 3)]]: ‖x̂_0,k − 0‖_∞ − tol = 0 and κ ln 3, σ = 0.5 and 0.75,
#: C σ = 1 and 1.5, mean 1.25, times ᾱ = 0.3125.
X0_HAT_0 = torch.tensor([[0.1, 0.0], [0.0, -(0.1 + KAPPA * LN3)]], dtype=torch.float64)
EPS_0 = torch.full((2, 2), 0.4, dtype=torch.float64)
X_T_0 = 0.5 * X0_HAT_0 + math.sqrt(0.75) * EPS_0
#: Window 1 at t = 1 (ᾱ = 1, so x̂_0 = x_t whatever ε̂) against a* = 0.3 everywhere: |x − a*| =
#: [[0.1, 0.01], [0.1, 0.05]], ‖·‖_∞ = tol at both steps, σ = 0.5, C σ = 1, mean 1, times 1 = 1.
X_T_1 = torch.tensor([[0.4, 0.31], [0.2, 0.25]], dtype=torch.float64)
REFERENCE = torch.stack([torch.zeros(2, 2), torch.full((2, 2), 0.3)]).to(torch.float64)
H_0, H_1 = 0.3125, 1.0


def off_reference_case(eps_1: float = 0.0) -> NoisePrediction:
    eps = torch.stack([EPS_0, torch.full((2, 2), eps_1, dtype=torch.float64)])
    return prediction(eps, noisy=torch.stack([X_T_0, X_T_1]), t=[0, 1])


def off_reference(case: NoisePrediction, batch: Windows, temperature: float = KAPPA) -> float:
    return off_reference_loss(
        IdentityDecoder(), case, batch, c_unused=C_UNUSED, tol=TOL, temperature=temperature
    ).item()


def test_off_reference_term_on_the_denoised_chunk_by_hand() -> None:
    batch = windows([1.0, 1.0], reference=REFERENCE)
    # (0.3125 + 1) / 2
    assert off_reference(off_reference_case(), batch) == pytest.approx((H_0 + H_1) / 2)
    # at ᾱ = 1 the predicted noise does not enter x̂_0
    assert off_reference(off_reference_case(eps_1=0.7), batch) == pytest.approx((H_0 + H_1) / 2)


def test_off_reference_term_weights_windows_and_skips_those_without_a_reference() -> None:
    # (3 · 0.3125 + 1 · 1) / 4
    weighted = windows([3.0, 1.0], reference=REFERENCE)
    assert off_reference(off_reference_case(), weighted) == pytest.approx((3 * H_0 + H_1) / 4)
    # window 1 has no a*: only window 0 is left
    only_first = windows([1.0, 1.0], reference=REFERENCE, has_reference=[1.0, 0.0])
    assert off_reference(off_reference_case(), only_first) == pytest.approx(H_0)
    # no window has a*: 0
    none = windows([1.0, 1.0], reference=REFERENCE, has_reference=[0.0, 0.0])
    assert off_reference(off_reference_case(), none) == 0.0


def test_off_reference_term_follows_the_temperature_and_the_reference() -> None:
    only_first = windows([1.0, 1.0], reference=REFERENCE, has_reference=[1.0, 0.0])
    # κ doubled: the second step's σ(ln 3 / 2) = √3 / (√3 + 1); the first stays σ(0) = 0.5
    sigma = math.sqrt(3.0) / (math.sqrt(3.0) + 1.0)
    expected = 0.25 * C_UNUSED * (0.5 + sigma) / 2
    assert off_reference(off_reference_case(), only_first, 2 * KAPPA) == pytest.approx(expected)
    # a* equal to x̂_0 in window 0: distance 0 at both steps, σ(−tol / κ) = σ(−2) each
    on_reference = torch.stack([X0_HAT_0, REFERENCE[1]])
    at_reference = windows([1.0, 1.0], reference=on_reference, has_reference=[1.0, 0.0])
    expected = 0.25 * C_UNUSED / (1.0 + math.exp(2.0))
    assert off_reference(off_reference_case(), at_reference) == pytest.approx(expected)


# -- the total -----------------------------------------------------------------------------------
def test_total_adds_the_off_reference_term_scaled_by_rho_omega_unused() -> None:
    case = off_reference_case()._replace(noise=off_reference_case().noise_pred - ERRORS)
    batch = windows([1.0, 1.0], reference=REFERENCE)
    penalty = PenaltySpec(rho=0.5, omega_unused=0.3, c_unused=C_UNUSED, action_tolerance=TOL)
    loss = diffusion_policy_loss(IdentityDecoder(), case, batch, penalty, temperature=KAPPA)
    assert loss.denoising.item() == pytest.approx(1.5)
    assert loss.off_reference is not None
    assert loss.off_reference.item() == pytest.approx((H_0 + H_1) / 2)
    # 1.5 + 0.5 · 0.3 · 0.65625
    assert loss.total.item() == pytest.approx(1.5 + 0.15 * (H_0 + H_1) / 2)


@pytest.mark.parametrize("penalty", [None, PenaltySpec(rho=0.0, c_unused=C_UNUSED)])
def test_without_the_penalty_the_total_is_the_denoising_loss(penalty: PenaltySpec | None) -> None:
    case = off_reference_case()._replace(noise=off_reference_case().noise_pred - ERRORS)
    batch = windows([1.0, 1.0], reference=REFERENCE)
    loss = diffusion_policy_loss(IdentityDecoder(), case, batch, penalty, temperature=KAPPA)
    assert loss.off_reference is None
    assert loss.total is loss.denoising
    assert loss.total.item() == pytest.approx(1.5)
