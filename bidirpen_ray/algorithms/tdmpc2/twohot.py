"""Discrete-regression targets of TD-MPC2 (Hansen et al. 2024; paper §VI.D). Ray-free.

TD-MPC2's reward head and Q heads predict a categorical distribution over ``num_bins`` values
evenly spaced in *symlog* space, ``symlog(x) = sign(x) · log(1 + |x|)``, on ``[vmin, vmax]``; a
scalar target becomes the *two-hot* vector that puts its mass on the two bins around it (linear
interpolation), and the loss is the cross-entropy against that vector. Decoding is the expected
bin value, mapped back with ``symexp``. The round trip is exact inside the support and clips
outside it.

Written here: the few lines of Hansen et al.'s ``math.py``, with no library that ships them.
"""

from __future__ import annotations

import torch
from torch.nn import functional


def symlog(x: torch.Tensor) -> torch.Tensor:
    """``sign(x) · log(1 + |x|)``."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`symlog`: ``sign(x) · (exp(|x|) − 1)``."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


class TwoHot:
    """Encode scalars as two-hot vectors over symlog bins, decode logits to scalars.

    Args:
        num_bins: Bins of the support (TD-MPC2: 101); at least 2.
        vmin: Lowest bin, in symlog space (TD-MPC2: −10).
        vmax: Highest bin, in symlog space (TD-MPC2: +10).
    """

    def __init__(self, num_bins: int, vmin: float, vmax: float) -> None:
        if num_bins < 2:
            raise ValueError(f"two-hot targets need >= 2 bins, got {num_bins}")
        if not vmin < vmax:
            raise ValueError(f"two-hot support needs vmin < vmax, got [{vmin}, {vmax}]")
        self.num_bins = num_bins
        self.vmin, self.vmax = float(vmin), float(vmax)
        self.bin_size = (self.vmax - self.vmin) / (num_bins - 1)
        #: The support per (device, dtype), made once: a planning call decodes ~50 times.
        self._supports: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}

    def support(self, like: torch.Tensor) -> torch.Tensor:
        """The bin values (symlog space), ``[num_bins]``, on ``like``'s device and dtype."""
        key = (like.device, like.dtype)
        found = self._supports.get(key)
        if found is None:
            found = torch.linspace(
                self.vmin, self.vmax, self.num_bins, device=like.device, dtype=like.dtype
            )
            self._supports[key] = found
        return found

    def __getstate__(self) -> dict[str, object]:
        # Pickled with a module (RLlib ships it to EnvRunners): the cache is made again there.
        return {**self.__dict__, "_supports": {}}

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """``[..., 1]`` scalars → ``[..., num_bins]`` two-hot vectors (rows sum to 1)."""
        if x.shape[-1] != 1:
            raise ValueError(f"two-hot encodes [..., 1] scalars, got shape {tuple(x.shape)}")
        y = torch.clamp(symlog(x), self.vmin, self.vmax).squeeze(-1)
        position = (y - self.vmin) / self.bin_size
        low = torch.clamp(torch.floor(position), 0, self.num_bins - 1)
        high_weight = (position - low).unsqueeze(-1)
        low_index = low.long().unsqueeze(-1)
        high_index = torch.clamp(low_index + 1, max=self.num_bins - 1)
        out = torch.zeros(*y.shape, self.num_bins, device=x.device, dtype=x.dtype)
        out.scatter_(-1, low_index, 1 - high_weight)
        # scatter_add_: at the top bin low == high and the two weights add up to 1.
        return out.scatter_add_(-1, high_index, high_weight)

    def decode(self, logits: torch.Tensor) -> torch.Tensor:
        """``[..., num_bins]`` logits → ``[..., 1]`` scalars (expected bin value, symexp)."""
        probs = functional.softmax(logits, dim=-1)
        return symexp((probs * self.support(logits)).sum(-1, keepdim=True))

    def cross_entropy(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``[..., 1]``: the cross-entropy of ``logits`` against the two-hot of ``target``."""
        log_probs = functional.log_softmax(logits, dim=-1)
        return -(self.encode(target) * log_probs).sum(-1, keepdim=True)
