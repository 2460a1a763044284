"""Demonstrations as RLlib episodes, the offline half of RLPD's batches (Ball et al. 2023, §VI.B).

RLPD reads the experiment's one demo dataset (:class:`~bidirpen_ray.demos.maniskill_format.
DemoDataset`, prepared on the driver before the algorithm is built; docs/method.md "RLPD", paragraph
"Demos"): the grid maze's BFS demos, whose observations, move indices and rewards were recorded from
the env. Each demo becomes one finished episode whose infos follow the env's info contract
(:mod:`bidirpen_ray.info_keys`: φ(s) = the recorded cell, τ* = the demo itself, elapsed
steps, A* masks, actions taken, forward direction), so the one penalty path
(:func:`~bidirpen_ray.connectors.penalty_reward_shaping.episode_penalties`) shapes its rewards
exactly as the env wrapper shapes online ones: an optimal path that is its own reference costs
nothing under ``off_reference`` (r' = r), while ``coverage`` still charges the moves it never
used. Every info is tagged with :data:`~bidirpen_ray.info_keys.IS_DEMO` so the learner can
count the demo transitions it trains on. Nothing here builds or steps an env.

ManiSkill's motion-planning demos (continuous actions) are converted for the training env by
:mod:`bidirpen_ray.algorithms.bidir_rlpd.maniskill_demo_episodes` (sparse reward relabelled,
φ(s) read from the restored sim states); :func:`demo_episodes_for` serves both families, and
:func:`shaped_episode` is the shaping step they share.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from bidirpen_ray import info_keys, penalties
from bidirpen_ray.connectors.penalty_reward_shaping import episode_penalties
from bidirpen_ray.demos.maniskill_format import DemoDataset, DemoFileError, DemoTrajectory
from bidirpen_ray.envs.grid_maze import AGENT_CELL
from bidirpen_ray.envs.registry import ENV_REGISTRY
from bidirpen_ray.specs import PenaltySpec


def demo_infos(traj: DemoTrajectory, num_actions: int) -> list[dict[str, Any]]:
    """The T + 1 infos of a grid demo in the env's info contract (reset info first)."""
    where = f"trajectory {traj.episode_id}"
    if AGENT_CELL not in traj.env_states:
        raise DemoFileError(f"{where}: env_states/{AGENT_CELL} is missing (not a grid demo)")
    if traj.optimal_actions is None or traj.optimal_actions.shape[1] != num_actions:
        raise DemoFileError(f"{where}: optimal_actions [T + 1, {num_actions}] is missing")
    cells = np.asarray(traj.env_states[AGENT_CELL], dtype=np.int64)
    reference = tuple(map(tuple, cells.tolist()))
    actions = discrete_actions(traj)
    taken = np.zeros(num_actions, dtype=bool)
    infos = []
    for k in range(traj.length + 1):
        if k > 0:
            taken = taken.copy()
            taken[actions[k - 1]] = True
        infos.append(
            {
                info_keys.POSITION: cells[k],
                info_keys.REFERENCE: reference,
                info_keys.ELAPSED_STEPS: k,
                info_keys.OPTIMAL_ACTIONS: traj.optimal_actions[k],
                info_keys.ACTIONS_TAKEN: taken,
                info_keys.IS_REVERSE: False,
                info_keys.SUCCESS: bool(k == traj.length and traj.succeeded),
                info_keys.IS_DEMO: True,
            }
        )
    return infos


def discrete_actions(traj: DemoTrajectory) -> np.ndarray:
    """The demo's move indices, ``int64[T]`` (stored as ``[T, 1]``)."""
    if traj.actions.shape[1] != 1:
        raise DemoFileError(
            f"trajectory {traj.episode_id}: discrete actions must be [T, 1], got "
            f"{traj.actions.shape}"
        )
    return traj.actions[:, 0].astype(np.int64)


def demo_to_episode(
    traj: DemoTrajectory,
    penalty: PenaltySpec | None,
    observation_space: gym.Space[Any],
    action_space: gym.spaces.Discrete,
) -> SingleAgentEpisode:
    """One finished :class:`SingleAgentEpisode` holding ``traj`` (T steps, T + 1 observations).

    Rewards are the recorded env rewards shaped by ``penalty`` (None: left as recorded), and
    each step's info gets ``raw_reward`` and ``penalty`` (p_t) as from the env wrapper.
    """
    if traj.obs is None or traj.rewards is None:
        raise DemoFileError(f"trajectory {traj.episode_id}: RLPD needs its 'obs' and 'rewards'")
    if traj.obs.shape[1:] != tuple(observation_space.shape or ()):
        raise DemoFileError(
            f"trajectory {traj.episode_id}: observations of shape {traj.obs.shape[1:]}, the "
            f"env's are {observation_space.shape}"
        )
    return shaped_episode(
        list(traj.obs),
        demo_infos(traj, int(action_space.n)),
        [int(a) for a in discrete_actions(traj)],
        np.asarray(traj.rewards, dtype=np.float64),
        penalty,
        observation_space,
        action_space,
        terminated=bool(traj.terminated[-1]) if traj.terminated is not None else traj.succeeded,
    )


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


def demo_episodes_for(
    demos: DemoDataset,
    num_demos: int,
    penalty: PenaltySpec | None,
    observation_space: gym.Space[Any],
    action_space: gym.Space[Any],
    env_config: Mapping[str, Any] | None = None,
) -> list[SingleAgentEpisode]:
    """The first ``num_demos`` demos of ``demos`` as finished episodes, rewards shaped.

    Grid demos are read as recorded (:func:`demo_to_episode`); ManiSkill demos are converted
    for the training env by :func:`~bidirpen_ray.algorithms.bidir_rlpd.
    maniskill_demo_episodes.maniskill_episodes_for`, which needs its ``env_config`` (the
    RLlib ``{"name", "env_kwargs", ...}`` dict the env runners build their env from; the grid
    ignores it).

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
        from bidirpen_ray.algorithms.bidir_rlpd.maniskill_demo_episodes import (
            maniskill_episodes_for,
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


def first_demos(demos: DemoDataset, num_demos: int) -> tuple[DemoTrajectory, ...]:
    """The first ``num_demos`` trajectories of ``demos``.

    Raises:
        DemoFileError: ``num_demos`` < 1 or more than the file holds.
    """
    if not 1 <= num_demos <= len(demos.trajectories):
        raise DemoFileError(
            f"{demos.h5_path}: RLPD needs {num_demos} demos (algorithm.rlpd.num_demos), the file "
            f"holds {len(demos.trajectories)}"
        )
    return demos.trajectories[:num_demos]
