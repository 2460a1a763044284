"""Environments: the grid maze with true reverse dynamics, and the task registry.

The ManiSkill3 adapter is not imported here (it pulls in SAPIEN); it adds its tasks to
``ENV_REGISTRY`` itself.
"""

from bidirpen_ray.envs.grid_layouts import LAYOUTS, MazeLayout, resolve_layout
from bidirpen_ray.envs.grid_maze import (
    OBS_DIM,
    OBS_DIRECTION,
    POSITION_SLICE,
    GridMazeEnv,
    cell_features,
)
from bidirpen_ray.envs.grid_paths import (
    ACTION_INDEX,
    ACTION_NAMES,
    DIRECTIONS,
    INVERSE_ACTION,
    MOVES,
    NUM_ACTIONS,
    UNREACHABLE,
    Cell,
    Direction,
    Move,
    bfs_distances,
    next_cell,
    optimal_action_mask,
    optimal_path,
    path_actions,
)
from bidirpen_ray.envs.registry import (
    ENV_CONFIG_KWARGS_KEY,
    ENV_CONFIG_NAME_KEY,
    ENV_REGISTRY,
    EnvEntry,
    EnvFamily,
    add_env,
    available_envs,
    env_creator,
    get_entry,
    make_env,
    register_envs,
)

__all__ = [
    "ACTION_INDEX",
    "ACTION_NAMES",
    "DIRECTIONS",
    "ENV_CONFIG_KWARGS_KEY",
    "ENV_CONFIG_NAME_KEY",
    "ENV_REGISTRY",
    "INVERSE_ACTION",
    "LAYOUTS",
    "MOVES",
    "NUM_ACTIONS",
    "OBS_DIM",
    "OBS_DIRECTION",
    "POSITION_SLICE",
    "UNREACHABLE",
    "Cell",
    "Direction",
    "EnvEntry",
    "EnvFamily",
    "GridMazeEnv",
    "MazeLayout",
    "Move",
    "add_env",
    "available_envs",
    "bfs_distances",
    "cell_features",
    "env_creator",
    "get_entry",
    "make_env",
    "next_cell",
    "optimal_action_mask",
    "optimal_path",
    "path_actions",
    "register_envs",
    "resolve_layout",
]
