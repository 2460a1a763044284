"""π_target of the β·KL(π_θ ‖ π_target) term: a policy fit to demonstrations (§III.B, §VI.A).

Behaviour cloning by maximum likelihood on the demos' (observation, action) pairs: categorical
logits for discrete actions, a diagonal Gaussian (state-dependent mean, learned log-std) for
boxes. The fit is seeded, so a restored learner refits the same π_target from the same demos.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from bidirpen_ray.demos.grid_demos import Demo

logger = logging.getLogger(__name__)


class TargetPolicy(nn.Module):
    """A frozen MLP giving π_target's distribution inputs, laid out like RLlib's.

    Discrete: ``[N, A]`` logits. Box: ``[N, 2D]`` = mean ‖ log-std (RLlib's TorchDiagGaussian).
    """

    def __init__(self, obs_dim: int, action_space: gym.Space, hidden: Sequence[int]) -> None:
        super().__init__()
        self.discrete = isinstance(action_space, gym.spaces.Discrete)
        if self.discrete:
            out_dim = int(action_space.n)  # type: ignore[attr-defined]
        elif isinstance(action_space, gym.spaces.Box):
            out_dim = int(np.prod(action_space.shape))
        else:
            raise ValueError(f"π_target supports Discrete and Box actions, got {action_space}")
        layers: list[nn.Module] = []
        width = obs_dim
        for size in hidden:
            layers += [nn.Linear(width, size), nn.Tanh()]
            width = size
        layers.append(nn.Linear(width, out_dim))
        self.net = nn.Sequential(*layers)
        self.log_std = nn.Parameter(torch.zeros(out_dim), requires_grad=not self.discrete)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(obs)
        if self.discrete:
            return out
        return torch.cat([out, self.log_std.expand_as(out)], dim=-1)

    def log_likelihood(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        out = self.net(obs)
        if self.discrete:
            return torch.distributions.Categorical(logits=out).log_prob(actions.long())
        normal = torch.distributions.Normal(out, self.log_std.exp())
        return normal.log_prob(actions).sum(-1)


def fit_target_policy(
    demos: Sequence[Demo],
    action_space: gym.Space,
    *,
    hidden: Sequence[int],
    epochs: int,
    lr: float,
    seed: int,
) -> TargetPolicy:
    """Behaviour-clone ``demos`` into a frozen :class:`TargetPolicy` (full-batch Adam)."""
    if not demos:
        raise ValueError("π_target needs at least one demonstration")
    obs = torch.as_tensor(np.concatenate([d.obs[:-1] for d in demos]), dtype=torch.float32)
    actions = torch.as_tensor(np.concatenate([d.actions for d in demos]))
    generator_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        policy = TargetPolicy(obs.shape[-1], action_space, hidden)
        optimizer = torch.optim.Adam(policy.parameters(), lr=lr)
        for _ in range(epochs):
            loss = -policy.log_likelihood(obs, actions).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    finally:
        torch.random.set_rng_state(generator_state)
    logger.info("π_target fit on %d demo steps: final NLL %.4f", len(obs), float(loss.detach()))
    policy.requires_grad_(False)
    policy.eval()
    return policy
