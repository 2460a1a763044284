"""Demonstrations as RLlib episodes, the offline half of RLPD's batches (Ball et al. 2023).

:func:`~bidirpen_ray.demos.grid_demos.generate_grid_demos` replays BFS-optimal paths through the
training env itself, penalty wrapper included, so a demo's rewards are shaped exactly like the
online ones (an optimal path has zero deviation and only optimal actions: r' = r). Every info
is tagged with :data:`~bidirpen_ray.connectors.add_demo_flag_to_batch.DEMO_INFO_KEY` so the
learner can count the demo transitions it trains on.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from bidirpen_ray.algorithms.bidir_sac.transition_replay_buffer import TransitionReplayBuffer
from bidirpen_ray.connectors.add_demo_flag_to_batch import DEMO_INFO_KEY
from bidirpen_ray.demos.grid_demos import Demo, generate_grid_demos


def demo_to_episode(
    demo: Demo,
    observation_space: gym.Space[Any] | None = None,
    action_space: gym.Space[Any] | None = None,
) -> SingleAgentEpisode:
    """One finished :class:`SingleAgentEpisode` holding ``demo`` (T steps, T + 1 observations)."""
    infos = [{**info, DEMO_INFO_KEY: True} for info in demo.infos]
    episode = SingleAgentEpisode(
        observations=list(demo.obs),
        observation_space=observation_space,
        infos=infos,
        actions=[int(a) for a in demo.actions],
        action_space=action_space,
        rewards=[float(r) for r in demo.rewards],
        terminated=demo.terminated,
        len_lookback_buffer=0,
    )
    return episode.to_numpy()


def demo_replay_buffer(
    env_config: dict[str, Any],
    num_demos: int,
    *,
    seed: int = 0,
    observation_space: gym.Space[Any] | None = None,
    action_space: gym.Space[Any] | None = None,
) -> tuple[TransitionReplayBuffer, Sequence[Demo]]:
    """A uniform replay buffer filled with ``num_demos`` grid demos made from ``env_config``.

    Its capacity equals the demos' total length, so nothing is ever evicted.
    """
    demos = generate_grid_demos(env_config, num_demos, seed=seed)
    buffer = TransitionReplayBuffer(capacity=sum(len(d) for d in demos))
    buffer.add([demo_to_episode(d, observation_space, action_space) for d in demos])
    return buffer, demos
