"""π_target of the β·KL(π_θ ‖ π_target) term: a policy fit to demonstrations (§III.B, §VI.A).

Behaviour cloning by maximum likelihood on the (observation, action) pairs of the experiment's
demo dataset (:class:`~bidirpen_ray.demos.maniskill_format.DemoDataset`, the file every demo
consumer reads; docs/method.md "KL and Lagrangian baselines for PPO"): categorical logits for
discrete actions (the grid's BFS demos), a diagonal Gaussian (state-dependent mean, learned log-std)
for boxes (ManiSkill demos in the training controller). The fit is seeded, so a restored learner
refits the same π_target from the same file; nothing here builds or steps an env.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from bidirpen_ray.demos.maniskill_format import DemoDataset, DemoFileError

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


def demo_pairs(
    demos: DemoDataset,
    num_demos: int,
    observation_space: gym.Space,
    action_space: gym.Space,
) -> tuple[np.ndarray, np.ndarray]:
    """The (o_t, a_t) pairs of the first ``num_demos`` demos, in the policy's spaces.

    Returns ``float32[N, D]`` observations and ``int64[N]`` (discrete) or ``float32[N, A]``
    actions.

    Raises:
        DemoFileError: Too few demos, no recorded observations, or observations / actions of
            another shape than the policy's (e.g. demos in another controller).
    """
    where = demos.h5_path
    if num_demos < 1 or num_demos > len(demos.trajectories):
        raise DemoFileError(
            f"{where}: π_target needs {num_demos} demos (env.num_demos), the file holds "
            f"{len(demos.trajectories)}"
        )
    trajectories = demos.trajectories[:num_demos]
    missing = [t.episode_id for t in trajectories if t.obs is None]
    if missing:
        raise DemoFileError(f"{where}: trajectories {missing} have no 'obs'; π_target needs them")
    obs = np.concatenate([t.obs[:-1] for t in trajectories if t.obs is not None])
    if obs.shape[1:] != tuple(observation_space.shape or ()):
        raise DemoFileError(
            f"{where}: demo observations have shape {obs.shape[1:]}, the policy's are "
            f"{observation_space.shape}"
        )
    actions = np.concatenate([t.actions for t in trajectories])
    if isinstance(action_space, gym.spaces.Discrete):
        if actions.shape[1] != 1:
            raise DemoFileError(
                f"{where}: discrete demo actions must be [T, 1] move indices, got "
                f"{actions.shape[1]} columns"
            )
        return obs, actions[:, 0].astype(np.int64)
    if actions.shape[1:] != tuple(action_space.shape or ()):
        raise DemoFileError(
            f"{where}: demo actions have shape {actions.shape[1:]}, the policy's are "
            f"{action_space.shape} (demos in another controller: convert them, see "
            "`bidirpen demos generate --control-mode`)"
        )
    return obs, actions


def fit_target_policy(
    observations: np.ndarray,
    actions: np.ndarray,
    action_space: gym.Space,
    *,
    hidden: Sequence[int],
    epochs: int,
    lr: float,
    seed: int,
) -> TargetPolicy:
    """Behaviour-clone (o, a) pairs (:func:`demo_pairs`) into a frozen :class:`TargetPolicy`."""
    if len(observations) == 0:
        raise ValueError("π_target needs at least one demonstration step")
    obs = torch.as_tensor(observations, dtype=torch.float32)
    acts = torch.as_tensor(actions)
    generator_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        policy = TargetPolicy(obs.shape[-1], action_space, hidden)
        optimizer = torch.optim.Adam(policy.parameters(), lr=lr)
        for _ in range(epochs):
            loss = -policy.log_likelihood(obs, acts).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    finally:
        torch.random.set_rng_state(generator_state)
    logger.info("π_target fit on %d demo steps: final NLL %.4f", len(obs), float(loss.detach()))
    policy.requires_grad_(False)
    policy.eval()
    return policy
