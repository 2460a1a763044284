"""Chi et al.'s conditional 1-D UNet: ε̂(x_t, t | observations) over an action chunk (§VI.C).

The network of Diffusion Policy's CNN variant (Chi et al. 2023, §III.B "CNN-based"), as
ManiSkill's state-based baseline sizes it: the noisy chunk ``[B, T_p, A]`` is treated as an
A-channel signal over T_p steps; every residual block is two ``Conv1d → GroupNorm → Mish`` layers
whose first output is modulated by FiLM (a per-channel scale and bias predicted from the
condition); the condition is the diffusion step's sinusoidal embedding (through a small MLP)
concatenated with the flattened observation history ``[B, T_o · D]``. Down path: two blocks per
width in ``down_dims`` and a stride-2 convolution between widths; two blocks at the bottom; up
path mirrors it with skip connections; a last conv block and a 1×1 convolution back to A channels.
The chunk length must be divisible by ``2 ** (len(down_dims) − 1)``.

Written here: no maintained library ships this conditional network (``diffusers``' UNet1DModel
has no FiLM observation conditioning).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import cast

import torch
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    """The diffusion step t as ``[sin(t ω_k), cos(t ω_k)]``, ω_k geometric from 1 to 1e-4."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"the step embedding's size must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10_000) * torch.arange(half) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    freqs: torch.Tensor

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConvBlock(nn.Sequential):
    """``Conv1d → GroupNorm → Mish``, length-preserving."""

    def __init__(self, channels_in: int, channels_out: int, kernel_size: int, groups: int) -> None:
        super().__init__(
            nn.Conv1d(channels_in, channels_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(groups, channels_out),
            nn.Mish(),
        )


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the first one's output is ``scale · h + bias`` from the condition."""

    def __init__(
        self, channels_in: int, channels_out: int, cond_dim: int, kernel_size: int, groups: int
    ) -> None:
        super().__init__()
        self.first = ConvBlock(channels_in, channels_out, kernel_size, groups)
        self.second = ConvBlock(channels_out, channels_out, kernel_size, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * channels_out))
        self.skip = (
            nn.Conv1d(channels_in, channels_out, 1)
            if channels_in != channels_out
            else nn.Identity()
        )
        self.channels_out = channels_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.first(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.second(scale * h + bias)
        out: torch.Tensor = h + self.skip(x)
        return out


class UnetLevel(nn.Module):
    """Two FiLM residual blocks, then a resampling (stride-2 down, transposed up, or none)."""

    def __init__(
        self,
        channels_in: int,
        channels_out: int,
        cond_dim: int,
        kernel_size: int,
        groups: int,
        resample: nn.Module,
    ) -> None:
        super().__init__()
        self.first = FiLMResidualBlock(channels_in, channels_out, cond_dim, kernel_size, groups)
        self.second = FiLMResidualBlock(channels_out, channels_out, cond_dim, kernel_size, groups)
        self.resample = resample

    def blocks(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The two residual blocks (the skip connection is taken here, before resampling)."""
        out: torch.Tensor = self.second(self.first(x, cond), cond)
        return out


class ConditionalUnet1D(nn.Module):
    """ε̂(x_t, t | obs): ``[B, T_p, A]`` noisy chunk, ``[B]`` steps, ``[B, C]`` condition."""

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        *,
        down_dims: Sequence[int],
        step_embed_dim: int,
        kernel_size: int,
        n_groups: int,
    ) -> None:
        super().__init__()
        if not down_dims:
            raise ValueError("down_dims needs at least one width")
        for width in down_dims:
            if width % n_groups:
                raise ValueError(
                    f"every down_dims width must be divisible by n_groups ({n_groups})"
                )
        self.step_embedding = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        film = step_embed_dim + cond_dim
        widths = [action_dim, *down_dims]
        pairs = list(itertools.pairwise(widths))
        self.down = nn.ModuleList(
            UnetLevel(
                w_in,
                w_out,
                film,
                kernel_size,
                n_groups,
                nn.Conv1d(w_out, w_out, 3, stride=2, padding=1)
                if i < len(pairs) - 1
                else nn.Identity(),
            )
            for i, (w_in, w_out) in enumerate(pairs)
        )
        bottom = down_dims[-1]
        self.middle = UnetLevel(bottom, bottom, film, kernel_size, n_groups, nn.Identity())
        # Every up level upsamples: the finest level's skip is not used (as in Chi et al.).
        self.up = nn.ModuleList(
            UnetLevel(
                2 * w_out,
                w_in,
                film,
                kernel_size,
                n_groups,
                nn.ConvTranspose1d(w_in, w_in, 4, stride=2, padding=1),
            )
            for w_in, w_out in reversed(pairs[1:])
        )
        self.final = nn.Sequential(
            ConvBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )
        self.downsampling = 2 ** (len(down_dims) - 1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if x.shape[1] % self.downsampling:
            raise ValueError(
                f"the chunk length {x.shape[1]} must be divisible by {self.downsampling} "
                "(2 ** (len(down_dims) - 1))"
            )
        film = torch.cat([self.step_embedding(t), cond], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for level in cast(list[UnetLevel], list(self.down)):
            h = level.blocks(h, film)
            skips.append(h)
            h = level.resample(h)
        h = self.middle.blocks(h, film)
        for level in cast(list[UnetLevel], list(self.up)):
            h = level.resample(level.blocks(torch.cat([h, skips.pop()], dim=1), film))
        out: torch.Tensor = self.final(h).transpose(1, 2)
        return out
