"""Grid maze demonstrations as RLlib episodes (§VI.B: the demos every algorithm trains on).

The experiment's one demo dataset (:class:`~bidirpen_ray.demos.maniskill_format.DemoDataset`,
prepared on the driver before the algorithm is built; docs/method.md "RLPD", paragraph "Demos")
holds, on the grid maze, BFS demos whose observations, move indices and rewards were recorded from
the env. Each demo becomes one finished episode whose infos follow the env's info contract
(:mod:`bidirpen_ray.info_keys`: φ(s) = the recorded cell, τ* = the demo itself, elapsed
steps, A* masks, actions taken, forward direction), so the one penalty path
(:func:`~bidirpen_ray.algorithms.demo_episodes.shaping.shaped_episode`, i.e.
:func:`~bidirpen_ray.connectors.penalty_reward_shaping.episode_penalties`) shapes its rewards
exactly as the env wrapper shapes online ones: an optimal path that is its own reference costs
nothing under ``off_reference`` (r' = r), while ``coverage`` still charges the moves it never
used. Every info is tagged with :data:`~bidirpen_ray.info_keys.IS_DEMO` so the learner can
count the demo transitions it trains on. Nothing here builds or steps an env.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from bidirpen_ray import info_keys
from bidirpen_ray.algorithms.demo_episodes.shaping import shaped_episode
from bidirpen_ray.demos.maniskill_format import DemoFileError, DemoTrajectory
from bidirpen_ray.envs.grid_maze import AGENT_CELL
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
