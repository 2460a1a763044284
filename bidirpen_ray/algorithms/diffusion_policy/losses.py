"""Diffusion Policy's losses (Chi et al. 2023; paper §VI.C; docs/method.md, "Diffusion Policy").
Ray-free.

On a minibatch of ``B`` training windows (:mod:`~bidirpen_ray.algorithms.diffusion_policy.
windows`: demos and, with self-imitation, successful rollouts), each with its episode's weight
``w_i = exp(−ρ · P_total / T)`` (1 with the penalty off), and the module's noise prediction on it
(t ~ U{0, T−1}, ε ~ N(0, I), ``x_t = √ᾱ_t x_0 + √(1 − ᾱ_t) ε``, ε̂ = ε̂(x_t, t | obs)):

* **denoising** (DDPM, ε-prediction): ``L_ε = Σ_i w_i · mean_{k,d}(ε̂_i − ε_i)² / Σ_i w_i``; with
  every weight 1 it is Chi et al.'s plain mean;
* **off-reference** (penalty on): on the denoised chunk ``x̂_0 = (x_t − √(1 − ᾱ_t) ε̂) / √ᾱ_t`` in
  action units, per chunk step k the smooth surrogate ``C_unused · σ((‖x̂_0,k − a*_k‖_∞ − tol) / κ)``
  of §VI.D's off-reference term (:func:`~bidirpen_ray.penalties.
  smooth_unused_action_off_reference_continuous`), averaged over the chunk, times ᾱ_t (x̂_0 is a
  division by √ᾱ_t: at the noisiest steps its gradient would be ~1/√ᾱ_t, up to 2000 for
  T = 100; ᾱ_t bounds it), and weighted by w_i over the windows that carry a*;
* the total ``L_ε + ρ · ω_unused · L_aux`` (the unused term's own scale in p_t); without the
  penalty (or ρ = 0) just ``L_ε``.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import torch

from bidirpen_ray import penalties
from bidirpen_ray.specs import PenaltySpec


class Windows(NamedTuple):
    """A minibatch of ``B`` training windows, batch first (the columns of :mod:`.windows`).

    Attributes:
        obs: ``[B, T_o, D]``, the observation history each chunk is conditioned on.
        actions: ``[B, T_p, A]``, the chunk the module noised (env action units).
        reference_actions: ``[B, T_p, A]``, a* of the chunk's steps (zeros where unknown).
        has_reference: ``[B]``, 1 where the window carries a*.
        weights: ``[B]``, the episode's self-imitation weight ``exp(−ρ · P_total / T)``.
        is_demo: ``[B]``, 1 for a demonstration's window.
    """

    obs: torch.Tensor
    actions: torch.Tensor
    reference_actions: torch.Tensor
    has_reference: torch.Tensor
    weights: torch.Tensor
    is_demo: torch.Tensor


class NoisePrediction(NamedTuple):
    """The module's training forward pass on :class:`Windows`.

    Attributes:
        noise: ``[B, T_p, A]``, the drawn ε.
        noise_pred: ``[B, T_p, A]``, the network's ε̂.
        noisy_actions: ``[B, T_p, A]``, x_t (normalised action units).
        diffusion_t: ``[B]`` long, the drawn t.
    """

    noise: torch.Tensor
    noise_pred: torch.Tensor
    noisy_actions: torch.Tensor
    diffusion_t: torch.Tensor


class DiffusionSchedule(Protocol):
    """What the off-reference term asks of the noise schedule (:class:`~.noise_schedule.
    NoiseSchedule` is one)."""

    @property
    def alphas_cumprod(self) -> torch.Tensor: ...

    def predict_x0(
        self, x_t: torch.Tensor, noise_pred: torch.Tensor, t: torch.Tensor
    ) -> torch.Tensor: ...


class ChunkDecoder(Protocol):
    """What the off-reference term asks of the model: its schedule, and the map from normalised
    chunks to env action units (the RL module is one)."""

    @property
    def schedule(self) -> DiffusionSchedule: ...

    def denormalized_actions(self, actions: torch.Tensor) -> torch.Tensor: ...


class DiffusionPolicyLoss(NamedTuple):
    """The total loss and its parts; ``off_reference`` is ``None`` without the penalty's term."""

    total: torch.Tensor
    denoising: torch.Tensor
    off_reference: torch.Tensor | None


def weighted_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``Σ w_i v_i / Σ w_i`` (0 when every weight is 0)."""
    total = weights.sum()
    return torch.where(total > 0, (weights * values).sum() / total.clamp_min(1e-12), 0.0 * total)


def denoising_loss(prediction: NoisePrediction, windows: Windows) -> torch.Tensor:
    """``L_ε``: the mean squared noise error of each window (over its chunk steps and action
    dims), averaged over the windows with their weights ``w_i``."""
    per_window = ((prediction.noise_pred - prediction.noise) ** 2).flatten(1).mean(dim=1)
    return weighted_mean(per_window, windows.weights)


def off_reference_loss(
    model: ChunkDecoder,
    prediction: NoisePrediction,
    windows: Windows,
    *,
    c_unused: float,
    tol: float,
    temperature: float,
) -> torch.Tensor:
    """``L_aux`` before its scale ``ρ · ω_unused``: the penalty core's smooth unused-action term
    (C_unused included) on x̂_0, averaged over the chunk, times ᾱ_t, weighted by ``w_i`` over the
    windows with a*."""
    t = prediction.diffusion_t
    x0_hat = model.schedule.predict_x0(prediction.noisy_actions, prediction.noise_pred, t)
    chunk = model.denormalized_actions(x0_hat)
    per_window = penalties.smooth_unused_action_off_reference_continuous(
        chunk,
        windows.reference_actions,
        c_unused=c_unused,
        tol=tol,
        temperature=temperature,
    ).mean(dim=-1)
    abar = model.schedule.alphas_cumprod.to(chunk.dtype)[t]
    weights = windows.weights * windows.has_reference
    return weighted_mean(abar * per_window, weights)


def diffusion_policy_loss(
    model: ChunkDecoder,
    prediction: NoisePrediction,
    windows: Windows,
    penalty: PenaltySpec | None,
    temperature: float,
) -> DiffusionPolicyLoss:
    """``L_ε``, plus ``ρ · ω_unused · L_aux`` with the penalty on and ρ > 0 (module docstring);
    ``temperature`` is κ (``algorithm.dp.aux_temperature``)."""
    denoising = denoising_loss(prediction, windows)
    if penalty is None or not penalty.rho > 0:
        return DiffusionPolicyLoss(denoising, denoising, None)
    aux = off_reference_loss(
        model,
        prediction,
        windows,
        c_unused=penalty.c_unused,
        tol=penalty.action_tolerance,
        temperature=temperature,
    )
    return DiffusionPolicyLoss(denoising + penalty.rho * penalty.omega_unused * aux, denoising, aux)
