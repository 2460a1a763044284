"""The steps both demo families share: the first demos of a dataset, and one shaped episode.

:func:`shaped_episode` is the one shaping path of demo episodes: the penalty p_t of
:func:`~bidirpen_ray.connectors.penalty_reward_shaping.episode_penalties` on the episode itself,
r'_t = r_t − ρ · p_t (§III.B), exactly as the env wrapper shapes online rewards. Imports neither
family module (:mod:`~bidirpen_ray.algorithms.demo_episodes.grid`,
:mod:`~bidirpen_ray.algorithms.demo_episodes.maniskill`); both import it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from bidirpen_ray import info_keys, penalties
from bidirpen_ray.connectors.penalty_reward_shaping import episode_penalties
from bidirpen_ray.demos.maniskill_format import DemoDataset, DemoFileError, DemoTrajectory
from bidirpen_ray.specs import PenaltySpec


def shaped_episode(
    observations: list[Any],
    infos: list[dict[str, Any]],
    actions: list[Any],
    raw_rewards: np.ndarray,
    penalty: PenaltySpec | None,
    observation_space: gym.Space[Any],
    action_space: gym.Space[Any],
    *,
    terminated: bool,
    truncated: bool = False,
) -> SingleAgentEpisode:
    """A finished demo episode whose rewards are ``raw_rewards`` shaped by ``penalty``.

    The one shaping path of both task families: p_t comes from
    :func:`~bidirpen_ray.connectors.penalty_reward_shaping.episode_penalties` on the episode
    itself (the infos carry φ(s), τ*, a*_t / A*_t as the env reports them), and
    r'_t = r_t − ρ · p_t (§III.B); step t's info (index t + 1) then gets ``raw_reward`` and
    ``penalty`` as from the env wrapper. ``penalty`` None leaves the rewards as given.
    """
    rewards = raw_rewards
    if penalty is not None:
        probe = _episode(
            observations,
            infos,
            actions,
            raw_rewards,
            observation_space,
            action_space,
            terminated=terminated,
            truncated=truncated,
        )
        p_t = np.asarray(episode_penalties([probe], penalty)[0][0], dtype=np.float64)
        rewards = np.asarray(penalties.adjusted_rewards(raw_rewards, p_t, rho=penalty.rho))
        infos = list(infos)
        for t in range(len(actions)):
            infos[t + 1] = {
                **infos[t + 1],
                info_keys.RAW_REWARD: float(raw_rewards[t]),
                info_keys.STEP_PENALTY: float(p_t[t]),
            }
    return _episode(
        observations,
        infos,
        actions,
        rewards,
        observation_space,
        action_space,
        terminated=terminated,
        truncated=truncated,
    )


def _episode(
    observations: list[Any],
    infos: list[dict[str, Any]],
    actions: list[Any],
    rewards: np.ndarray,
    observation_space: gym.Space[Any],
    action_space: gym.Space[Any],
    *,
    terminated: bool,
    truncated: bool,
) -> SingleAgentEpisode:
    episode = SingleAgentEpisode(
        observations=observations,
        observation_space=observation_space,
        infos=infos,
        actions=actions,
        action_space=action_space,
        rewards=[float(r) for r in rewards],
        terminated=terminated,
        truncated=truncated,
        len_lookback_buffer=0,
    )
    return episode.to_numpy()


def first_demos(demos: DemoDataset, num_demos: int) -> tuple[DemoTrajectory, ...]:
    """The first ``num_demos`` trajectories of ``demos``.

    Raises:
        DemoFileError: ``num_demos`` < 1 or more than the file holds.
    """
    if not 1 <= num_demos <= len(demos.trajectories):
        raise DemoFileError(
            f"{demos.h5_path}: {num_demos} demos asked for (env.num_demos), the file holds "
            f"{len(demos.trajectories)}"
        )
    return demos.trajectories[:num_demos]
