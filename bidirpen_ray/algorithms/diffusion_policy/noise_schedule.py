"""The DDPM noise schedule of Diffusion Policy and its DDIM sampler (§VI.C). Ray-free.

§VI.C's forward process is ``Q(x_t | x_0) = N(x_t; √ᾱ_t x_0, (1 − ᾱ_t) I)``; Chi et al. (and
ManiSkill's state-based baseline) use ``T = 100`` training steps with the squared-cosine
schedule of Nichol & Dhariwal (2021): ``ᾱ(s) = f(s) / f(0)``,
``f(s) = cos²((s / T + 0.008) / 1.008 · π / 2)``, realised as
``β_t = min(1 − ᾱ(t + 1) / ᾱ(t), 0.999)`` and ``ᾱ_t = Π_{i ≤ t} (1 − β_i)`` (so ᾱ_t is the
closed form exactly wherever the 0.999 cap does not bind: only the last step).
The network predicts the noise ε; the denoised chunk is
``x̂_0 = (x_t − √(1 − ᾱ_t) ε̂) / √ᾱ_t`` (docs/method.md, "Diffusion Policy": the auxiliary term is
computed on it). Inference runs DDIM (Song et al. 2021, η = 0) on ``num_inference_steps`` evenly
spaced steps of the training schedule, clipping x̂_0 to the normalised action box [−1, 1] at
every step (``clip_sample`` in Chi et al.'s configs).

Written here rather than taken from ``diffusers``: the two schedulers are these few lines, and
``diffusers`` would add huggingface_hub, safetensors and its model zoo to every install.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

#: The cap on β_t of the squared-cosine schedule (Nichol & Dhariwal 2021).
MAX_BETA = 0.999
#: The offset s of the squared-cosine schedule.
COSINE_OFFSET = 0.008


def cosine_alpha_bar(s: torch.Tensor, num_steps: int) -> torch.Tensor:
    """``f(s) = cos²((s / T + 0.008) / 1.008 · π / 2)``, not divided by f(0)."""
    return torch.cos((s / num_steps + COSINE_OFFSET) / (1 + COSINE_OFFSET) * math.pi / 2) ** 2


class NoiseSchedule:
    """β_t, ᾱ_t of the squared-cosine DDPM schedule over ``num_steps`` steps (t = 0 … T−1).

    Attributes:
        betas: β_t, ``[T]`` float64.
        alphas_cumprod: ᾱ_t = Π_{i ≤ t} (1 − β_i), ``[T]`` float64.
    """

    def __init__(self, num_steps: int) -> None:
        if num_steps < 1:
            raise ValueError(f"the noise schedule needs >= 1 diffusion steps, got {num_steps}")
        self.num_steps = num_steps
        t = torch.arange(num_steps, dtype=torch.float64)
        ratio = cosine_alpha_bar(t + 1, num_steps) / cosine_alpha_bar(t, num_steps)
        self.betas = torch.clamp(1 - ratio, max=MAX_BETA)
        self.alphas_cumprod = torch.cumprod(1 - self.betas, dim=0)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """A sample of ``Q(x_t | x_0)``: ``√ᾱ_t x_0 + √(1 − ᾱ_t) ε`` (t per batch row)."""
        abar = self._per_row(t, x0)
        return abar.sqrt() * x0 + (1 - abar).sqrt() * noise

    def predict_x0(self, x_t: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x̂_0 = (x_t − √(1 − ᾱ_t) ε̂) / √ᾱ_t`` (t per batch row)."""
        abar = self._per_row(t, x_t)
        return (x_t - (1 - abar).sqrt() * eps) / abar.sqrt()

    def ddim_timesteps(self, num_inference_steps: int) -> list[int]:
        """The DDIM steps, descending: ``k · ⌊T / n⌋`` for k = n−1 … 0 (diffusers' "leading")."""
        if not 1 <= num_inference_steps <= self.num_steps:
            raise ValueError(
                f"num_inference_steps must lie in [1, {self.num_steps}], got {num_inference_steps}"
            )
        ratio = self.num_steps // num_inference_steps
        return [k * ratio for k in range(num_inference_steps - 1, -1, -1)]

    @torch.no_grad()
    def ddim_sample(
        self,
        predict_noise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        shape: tuple[int, ...],
        num_inference_steps: int,
        generator: torch.Generator | None = None,
        clip: float = 1.0,
    ) -> torch.Tensor:
        """Deterministic DDIM (η = 0) from ``x_T ~ N(0, I)`` of ``shape``.

        Args:
            predict_noise: ``ε̂(x_t, t)``, t a ``[B]`` long tensor.
            shape: ``[B, horizon, action_dim]``.
            num_inference_steps: Denoising steps (evenly spaced on the training schedule).
            generator: The noise's generator (None: torch's global one).
            clip: x̂_0 is clipped to ``[−clip, clip]`` at every step (the normalised box).
        """
        x = torch.randn(shape, generator=generator)
        timesteps = self.ddim_timesteps(num_inference_steps)
        ratio = self.num_steps // num_inference_steps
        abar_all = self.alphas_cumprod.to(torch.float32)
        for t in timesteps:
            t_batch = torch.full((shape[0],), t, dtype=torch.long)
            eps = predict_noise(x, t_batch)
            abar = abar_all[t]
            x0 = ((x - (1 - abar).sqrt() * eps) / abar.sqrt()).clamp(-clip, clip)
            # ε consistent with the clipped x̂_0, so x_{t'} lies on the DDIM path through it.
            eps = (x - abar.sqrt() * x0) / (1 - abar).sqrt()
            prev = t - ratio
            abar_prev = abar_all[prev] if prev >= 0 else torch.tensor(1.0)
            x = abar_prev.sqrt() * x0 + (1 - abar_prev).sqrt() * eps
        return x

    def _per_row(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        abar = self.alphas_cumprod.to(device=like.device, dtype=like.dtype)[t]
        return abar.reshape(-1, *([1] * (like.dim() - 1)))
