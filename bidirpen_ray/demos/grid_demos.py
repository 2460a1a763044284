"""BFS-optimal grid-maze demonstrations, written in ManiSkill's trajectory format (§III.A, §III.C).

The grid's "motion planner" is breadth-first search: for reset seed i the demo is the env's own
reference actions (``reference_actions()``, the BFS path τ*_F from the seed's start cell to the
goal) executed step by step in a plain :class:`~bidirpen_ray.envs.grid_maze.GridMazeEnv`, so a
demo's observations and rewards are exactly what an agent following τ* sees. The pair written here
is the layout :func:`~bidirpen_ray.demos.maniskill_format.load_demos` reads (docs/method.md
"Reference trajectories"): one ``traj_<i>`` group per demo with ``actions [T, 1]`` (move indices),
``env_states`` (``agent_cell [T + 1, 2]``), ``obs [T + 1, D]``, ``rewards``, ``success``,
``terminated``, ``truncated``, ``fail`` (``[T]``) and ``optimal_actions [T + 1, 8]`` (A* of each
state); the JSON holds ``env_info`` (task id, the env kwargs, horizon) and each episode's seed and
``control_mode``. The same file then feeds the reverse curriculum, RLPD's offline buffer and
``ppo_kl``'s π_target, like ManiSkill's motion-planning demos.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bidirpen_ray.demos.maniskill_format import demo_file_pair
from bidirpen_ray.envs.registry import make_env

logger = logging.getLogger(__name__)

#: ``source_type`` of the JSON (ManiSkill uses e.g. ``motionplanning``).
SOURCE_TYPE = "bfs"


def write_grid_demos(
    env_id: str,
    env_kwargs: Mapping[str, Any],
    num_demos: int,
    path: str | Path,
    *,
    first_seed: int = 0,
) -> Path:
    """Replay the BFS reference of ``num_demos`` forward resets and write them as one pair.

    Args:
        env_id: A grid task of the registry (e.g. ``GridMaze-8x8-v0``).
        env_kwargs: Its constructor kwargs (``random_start``, ``min_start_distance``,
            ``observation``, ...); recorded as ``env_info.env_kwargs``.
        num_demos: Number of demos, reset seeds ``first_seed … first_seed + num_demos − 1``.
        path: The ``.h5`` to write (the ``.json`` goes beside it); parent folders are made.
        first_seed: First reset seed.

    Returns:
        The ``.h5`` path.

    Raises:
        ValueError: ``num_demos < 1``, or a replayed reference that does not reach the goal (a
            broken reference would silently poison every consumer).
    """
    if num_demos < 1:
        raise ValueError(f"number of demos must be >= 1, got {num_demos}")
    import h5py  # deferred like the reader

    h5_path, json_path = demo_file_pair(path)
    h5_path.parent.mkdir(parents=True, exist_ok=True)
    env = make_env(env_id, **dict(env_kwargs))
    base: Any = env.unwrapped
    episodes: list[dict[str, Any]] = []
    try:
        with h5py.File(h5_path, "w") as h5:
            for i in range(num_demos):
                seed = first_seed + i
                episode = _record(env, base, seed)
                _write_group(h5.create_group(f"traj_{i}"), episode)
                episodes.append(
                    {
                        "episode_id": i,
                        "episode_seed": seed,
                        "reset_kwargs": {"seed": seed, "options": {}},
                        "control_mode": base.control_mode,
                        "elapsed_steps": len(episode["actions"]),
                        "success": True,
                        "info": {"start_cell": episode["env_states"][0].tolist()},
                    }
                )
    finally:
        env.close()
    meta = {
        "env_info": {
            "env_id": env_id,
            "env_kwargs": dict(env_kwargs),
            "max_episode_steps": int(base.max_episode_steps),
        },
        "source_type": SOURCE_TYPE,
        "source_desc": "breadth-first-search optimal paths of the grid maze (§III.A)",
        "episodes": episodes,
    }
    json_path.write_text(json.dumps(meta, indent=2))
    logger.info("wrote %d BFS demos of %s to %s", num_demos, env_id, h5_path)
    return h5_path


def _record(env: Any, base: Any, seed: int) -> dict[str, np.ndarray]:
    """One demo: reset with ``seed`` as a training forward reset does, walk the BFS reference."""
    obs, info = env.reset(seed=seed)
    if info["is_reverse"]:
        raise ValueError("grid demos are forward episodes; build the env without reverse_step")
    actions = np.asarray(base.reference_actions(), dtype=np.int64)
    observations, cells, masks = [obs], [base.state_dict()["agent_cell"]], [info["optimal_actions"]]
    rewards: list[float] = []
    terminated = False
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        cells.append(base.state_dict()["agent_cell"])
        masks.append(info["optimal_actions"])
        rewards.append(float(reward))
        if terminated or truncated:
            break
    if not terminated or len(rewards) != len(actions):
        raise ValueError(f"the BFS reference of reset seed {seed} did not reach the goal")
    steps = len(rewards)
    return {
        "actions": actions.reshape(steps, 1),
        "env_states": np.asarray(cells, dtype=np.int64),
        "obs": np.asarray(observations, dtype=np.float32),
        "rewards": np.asarray(rewards, dtype=np.float32),
        "success": np.arange(1, steps + 1) == steps,
        "terminated": np.arange(1, steps + 1) == steps,
        "optimal_actions": np.asarray(masks, dtype=bool),
    }


def _write_group(group: Any, episode: Mapping[str, np.ndarray]) -> None:
    steps = len(episode["actions"])
    group.create_dataset("actions", data=episode["actions"])
    group.create_group("env_states").create_dataset("agent_cell", data=episode["env_states"])
    group.create_dataset("obs", data=episode["obs"])
    group.create_dataset("rewards", data=episode["rewards"])
    group.create_dataset("success", data=episode["success"])
    group.create_dataset("terminated", data=episode["terminated"])
    group.create_dataset("truncated", data=np.zeros(steps, dtype=bool))
    group.create_dataset("fail", data=np.zeros(steps, dtype=bool))
    group.create_dataset("optimal_actions", data=episode["optimal_actions"])
