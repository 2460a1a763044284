"""Registered task names and how to build them (one table, no if/elif chain over names).

One table, ``ENV_REGISTRY``, maps every task name this project knows to a gymnasium entry point
and its default kwargs. ``register_envs`` puts them into gymnasium's registry (idempotent),
``make_env`` builds one by name, and ``env_creator`` is the same thing in the shape RLlib's
``tune.register_env`` wants. The paper's ManiSkill3 tasks have rows of their own; any other
ManiSkill3 task id gets a row on first use (:func:`is_known_env`). Nothing here imports an
adapter until an env is built, so this module stays cheap to import and works without the
``[maniskill]`` extra (:func:`require_installed` says whether a task can be built here).

Example:
    >>> env = make_env("GridMaze-5x5-v0", reverse_probability=0.5)
    >>> env.unwrapped.layout.name
    'open5'
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Final, Literal, TypeAlias

import gymnasium as gym

from bidirpen_ray.envs.maniskill_extra import maniskill_installed, require_maniskill
from bidirpen_ray.envs.vulkan import INSTALL_COMMAND

logger = logging.getLogger(__name__)

EnvFamily: TypeAlias = Literal["grid_maze", "maniskill"]
"""Which adapter an entry belongs to; lets callers (demos, configs) dispatch by table lookup."""

_GRID_MAZE_ENTRY_POINT: Final = "bidirpen_ray.envs.grid_maze:GridMazeEnv"
_MANISKILL_ENTRY_POINT: Final = "bidirpen_ray.envs.maniskill:ManiSkillEnv"

ENV_CONFIG_NAME_KEY: Final = "name"
"""Key of the task name in an RLlib ``env_config`` (see :func:`env_creator`)."""
ENV_CONFIG_KWARGS_KEY: Final = "env_kwargs"
"""Key of the constructor kwargs in an RLlib ``env_config`` (see :func:`env_creator`)."""


@dataclass(frozen=True)
class EnvEntry:
    """One registered task.

    Attributes:
        name: The gymnasium id, ``"<Task>-v<N>"``.
        entry_point: ``"module:callable"`` that builds the env (not imported until made).
        family: Adapter the task belongs to.
        kwargs: Default constructor kwargs; ``make_env`` kwargs override them.
        description: One line for ``bidirpen`` listings.
    """

    name: str
    entry_point: str
    family: EnvFamily
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        # Read-only view: the defaults are shared by every env made from this entry.
        object.__setattr__(self, "kwargs", MappingProxyType(dict(self.kwargs)))


ENV_REGISTRY: dict[str, EnvEntry] = {
    entry.name: entry
    for entry in (
        EnvEntry(
            "GridMaze-5x5-v0",
            _GRID_MAZE_ENTRY_POINT,
            "grid_maze",
            {"layout": "open5"},
            "open 5x5 grid, the paper's numerical example (§III.D)",
        ),
        EnvEntry(
            "GridMaze-8x8-v0",
            _GRID_MAZE_ENTRY_POINT,
            "grid_maze",
            {"layout": "maze8"},
            "8x8 serpentine maze, 20-move optimal path (§III.A)",
        ),
        EnvEntry(
            "GridMaze-12x12-v0",
            _GRID_MAZE_ENTRY_POINT,
            "grid_maze",
            {"layout": "maze12"},
            "12x12 maze with dead ends and a loop, 34-move optimal path (§III.A)",
        ),
        *(
            EnvEntry(task, _MANISKILL_ENTRY_POINT, "maniskill", {"task_id": task}, text)
            for task, text in (
                ("PickCube-v1", "ManiSkill3: grasp a cube and move it to a goal (CPU sim, state)"),
                ("PushCube-v1", "ManiSkill3: push a cube onto a goal region (CPU sim, state)"),
                ("StackCube-v1", "ManiSkill3: stack one cube on another (CPU sim, state)"),
                ("PegInsertionSide-v1", "ManiSkill3: insert a peg into a side hole (CPU sim)"),
            )
        ),
    )
}
"""All tasks by name. Extend with :func:`add_env`, not by editing other modules."""


def available_envs() -> list[str]:
    """Sorted names of all registered tasks."""
    return sorted(ENV_REGISTRY)


def get_entry(name: str) -> EnvEntry:
    """The registry row for ``name``.

    Raises:
        ValueError: Unknown name; the message lists the valid ones.
    """
    try:
        return ENV_REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown env {name!r}; valid names: {available_envs()}") from None


def is_known_env(name: str) -> bool:
    """Whether ``name`` is registered here, or is a ManiSkill3 task id (then it is added).

    Only names shaped like gymnasium ids that are not in the table import ManiSkill. Without the
    ``[maniskill]`` extra such a name cannot be checked and is not known (the table's own
    ManiSkill rows still are); :func:`unknown_env_message` then says how to install the extra.
    """
    if name in ENV_REGISTRY:
        return True
    if "-v" not in name or not maniskill_installed():
        return False
    from bidirpen_ray.envs.maniskill import maniskill_task_ids

    if name not in maniskill_task_ids():
        return False
    add_env(EnvEntry(name, _MANISKILL_ENTRY_POINT, "maniskill", {"task_id": name}, "ManiSkill3"))
    return True


def unknown_env_message(name: str) -> str:
    """Why ``name`` is refused (``is_known_env(name)`` is False): the allowed names, and, where
    ``name`` might be a ManiSkill3 task id and the extra is missing, the command installing it."""
    text = f"unknown env {name!r}; allowed: {', '.join(available_envs())} or any ManiSkill3 task id"
    if "-v" in name and not maniskill_installed():
        text += (
            f" (other ManiSkill3 ids are checked against ManiSkill itself, which is not "
            f"installed here: `{INSTALL_COMMAND}` installs the [maniskill] extra)"
        )
    return text


def require_installed(name: str) -> None:
    """Raise unless the task ``name`` can be built here: a ManiSkill task needs the extra.

    Raises:
        ValueError: Unknown ``name`` (:func:`unknown_env_message`).
        ManiSkillNotInstalledError: ``name`` is a ManiSkill task and the ``[maniskill]`` extra
            is not installed (the message names the command that installs it).
    """
    if not is_known_env(name):
        raise ValueError(unknown_env_message(name))
    if ENV_REGISTRY[name].family == "maniskill":
        require_maniskill(f"env {name}")


def add_env(entry: EnvEntry, *, overwrite: bool = False) -> None:
    """Add a task to ``ENV_REGISTRY`` (and to gymnasium's registry).

    Raises:
        ValueError: ``entry.name`` exists already and ``overwrite`` is False.
    """
    if entry.name in ENV_REGISTRY and not overwrite:
        raise ValueError(f"env {entry.name!r} is already registered; pass overwrite=True")
    ENV_REGISTRY[entry.name] = entry
    if overwrite and entry.name in gym.registry:
        # gymnasium warns when an id is registered twice; drop the old spec first on purpose.
        del gym.registry[entry.name]
    _register_one(entry)


def _register_one(entry: EnvEntry) -> None:
    if entry.family == "maniskill":
        # ManiSkill registers these ids in gymnasium itself; ours are built directly.
        return
    if entry.name in gym.registry:
        return
    # No max_episode_steps here: the envs truncate themselves, and a TimeLimit wrapper on top
    # would hide the env's own horizon from make_env's kwargs.
    gym.register(id=entry.name, entry_point=entry.entry_point, kwargs=dict(entry.kwargs))
    logger.debug("registered %s -> %s", entry.name, entry.entry_point)


def register_envs() -> None:
    """Register every ``ENV_REGISTRY`` task with gymnasium. Safe to call any number of times."""
    for entry in ENV_REGISTRY.values():
        _register_one(entry)


def make_env(name: str, **kwargs: Any) -> gym.Env[Any, Any]:
    """Build the task ``name`` through ``gymnasium.make``; ``kwargs`` override the defaults.

    Every kwarg goes to the env constructor, ``max_episode_steps`` included (``gymnasium.make``
    would otherwise take that one for a ``TimeLimit`` wrapper). The result carries gymnasium's
    usual wrappers (order enforcing, passive env checker); project-specific methods such as
    ``reference_trajectory`` live on ``env.unwrapped``.

    Raises:
        ValueError: Unknown ``name`` (the message lists the valid ones), or bad kwargs.
    """
    if not is_known_env(name):
        get_entry(name)  # raises the error listing the valid names
    entry = get_entry(name)
    if entry.family == "maniskill":
        module_name, _, attr = entry.entry_point.partition(":")
        factory = getattr(importlib.import_module(module_name), attr)
        env: gym.Env[Any, Any] = factory(**{**entry.kwargs, **kwargs})
        return env
    register_envs()
    spec = gym.spec(entry.name)
    spec = dataclasses.replace(spec, kwargs={**spec.kwargs, **kwargs})
    return gym.make(spec)


def env_creator(env_config: Mapping[str, Any]) -> gym.Env[Any, Any]:
    """RLlib env creator: ``tune.register_env("bidirpen", env_creator)``.

    ``env_config`` holds ``{"name": <task>, "env_kwargs": {<constructor kwargs>}}``. Other top-level
    keys are left alone: the same ``env_config`` also carries settings for wrappers and
    connectors (weights that Tune searches travel in ``env_config``, never in closures). RLlib's
    ``EnvContext`` is a ``dict`` subclass, so it can be passed as is.

    Raises:
        ValueError: ``name`` missing or unknown, or ``kwargs`` not a mapping.
    """
    if ENV_CONFIG_NAME_KEY not in env_config:
        raise ValueError(
            f"env_config needs {ENV_CONFIG_NAME_KEY!r} (one of {available_envs()}); "
            f"got keys {sorted(env_config)}"
        )
    kwargs = env_config.get(ENV_CONFIG_KWARGS_KEY) or {}
    if not isinstance(kwargs, Mapping):
        raise ValueError(
            f"env_config[{ENV_CONFIG_KWARGS_KEY!r}] must be a mapping, got {type(kwargs).__name__}"
        )
    return make_env(str(env_config[ENV_CONFIG_NAME_KEY]), **dict(kwargs))
