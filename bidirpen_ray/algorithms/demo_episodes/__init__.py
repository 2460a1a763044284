"""Demonstrations as RLlib episodes, for every algorithm that trains on the demos (§VI.B).

The experiment's one demo dataset (:class:`~bidirpen_ray.demos.maniskill_format.DemoDataset`,
prepared on the driver before the algorithm is built) becomes finished
:class:`SingleAgentEpisode` s whose infos follow the env's info contract and whose rewards are
shaped by the one penalty path, exactly as the env wrapper shapes online ones: RLPD's offline
half (Ball et al. 2023), Diffusion Policy's training set and TD-MPC2's seeded replay all read
them through :func:`demo_episodes_for`.

* :mod:`~bidirpen_ray.algorithms.demo_episodes.shaping`: what both families share,
  :func:`~bidirpen_ray.algorithms.demo_episodes.shaping.first_demos` and
  :func:`~bidirpen_ray.algorithms.demo_episodes.shaping.shaped_episode`.
* :mod:`~bidirpen_ray.algorithms.demo_episodes.grid`: the grid maze's BFS demos, read as
  recorded (:func:`~bidirpen_ray.algorithms.demo_episodes.grid.demo_to_episode`).
* :mod:`~bidirpen_ray.algorithms.demo_episodes.maniskill`: ManiSkill's motion-planning demos
  (continuous actions), converted for the training env (reward relabelled, φ(s) read from the
  restored sim states; :func:`~bidirpen_ray.algorithms.demo_episodes.maniskill.
  maniskill_episodes_for`).

Both family modules import only ``shaping``; this module imports all three. The ManiSkill module
is imported eagerly: it needs nothing the grid path does not (ManiSkill itself is imported only
when its env is built).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from bidirpen_ray.algorithms.demo_episodes.grid import demo_to_episode
from bidirpen_ray.algorithms.demo_episodes.maniskill import maniskill_episodes_for
from bidirpen_ray.algorithms.demo_episodes.shaping import first_demos, shaped_episode
from bidirpen_ray.demos.maniskill_format import DemoDataset, DemoFileError
from bidirpen_ray.envs.registry import ENV_REGISTRY
from bidirpen_ray.specs import PenaltySpec

__all__ = [
    "demo_episodes_for",
    "demo_to_episode",
    "first_demos",
    "maniskill_episodes_for",
    "shaped_episode",
]


def demo_episodes_for(
    demos: DemoDataset,
    num_demos: int,
    penalty: PenaltySpec | None,
    observation_space: gym.Space[Any],
    action_space: gym.Space[Any],
    env_config: Mapping[str, Any] | None = None,
) -> list[SingleAgentEpisode]:
    """The first ``num_demos`` demos of ``demos`` as finished episodes, rewards shaped.

    Grid demos are read as recorded (:func:`~bidirpen_ray.algorithms.demo_episodes.grid.
    demo_to_episode`); ManiSkill demos are converted for the training env by
    :func:`~bidirpen_ray.algorithms.demo_episodes.maniskill.maniskill_episodes_for`, which
    needs its ``env_config`` (the RLlib ``{"name", "env_kwargs", ...}`` dict the env runners
    build their env from; the grid ignores it).

    Raises:
        DemoFileError: Fewer demos than asked for, grid demos without a discrete action set,
            or ManiSkill demos that do not fit the training env (see the ManiSkill function).
        ValueError: ManiSkill demos without ``env_config``.
    """
    entry = ENV_REGISTRY.get(demos.env_id)
    if entry is None or entry.family != "grid_maze":
        if env_config is None:
            raise ValueError(
                f"{demos.h5_path}: RLPD's {demos.env_id} demos are converted for the training "
                "env, so they need its env_config ({'name', 'env_kwargs'})"
            )
        return maniskill_episodes_for(
            demos, num_demos, penalty, observation_space, action_space, env_config=env_config
        )
    if not isinstance(action_space, gym.spaces.Discrete):
        raise DemoFileError(f"RLPD's demos need a discrete action set, got {action_space}")
    return [
        demo_to_episode(t, penalty, observation_space, action_space)
        for t in first_demos(demos, num_demos)
    ]
