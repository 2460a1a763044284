"""ManiSkill's own trajectory format: read and validate an ``.h5`` + ``.json`` demo pair.

The format is the one ManiSkill's ``RecordEpisode`` wrapper writes and its
``mani_skill.trajectory.replay_trajectory`` tool reads and converts (ManiSkill docs,
"Demonstrations"): the JSON holds ``env_info`` (``env_id``, ``env_kwargs``,
``max_episode_steps``) and one ``episodes`` entry per trajectory (``episode_id``,
``episode_seed``, ``reset_kwargs``, ``control_mode``, ``elapsed_steps``, ``success``); the HDF5
file holds a group ``traj_<episode_id>`` per episode with ``actions [T, A]``, ``env_states``
(a nested group whose leaves are ``[T + 1, ...]``), optionally ``obs [T + 1, D]``,
``rewards [T]``, ``success [T]``, ``fail [T]``, ``terminated [T]``, ``truncated [T]``.

This is the project's one demonstration type (docs/method.md "Reference trajectories"): the
reverse curriculum's start states, the penalty's references τ*, ``ppo_kl``'s behaviour-cloned
π_target and RLPD's offline buffer all read a :class:`DemoDataset`. ManiSkill demos we generate
(:mod:`bidirpen_ray.demos.motion_planning`) are written by ManiSkill's own ``RecordEpisode``, so
downloaded ManiSkill datasets load here and ours replay with ManiSkill's tool. The grid maze's BFS
demos (:mod:`bidirpen_ray.demos.grid_demos`) are written in the same layout (``env_states`` holds
the agent's cell, actions are move indices ``[T, 1]``) plus one optional dataset of ours,
``optimal_actions [T + 1, A]`` (the BFS-optimal move mask A* of every state, for discrete
action sets), which ManiSkill's tools ignore.

:func:`load_demos` checks the whole pair before it returns anything: a missing key, a length
that disagrees with ``elapsed_steps``, or another task id raises :class:`DemoFileError` naming
the file, the trajectory and the field; nothing is half-loaded.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

logger = logging.getLogger(__name__)

#: Keys every ``episodes`` entry of the JSON must have.
REQUIRED_EPISODE_KEYS: tuple[str, ...] = ("episode_id", "control_mode", "elapsed_steps")


class DemoFileError(ValueError):
    """A demo file pair is missing, malformed, or not what the caller asked for."""


NestedArrays = dict[str, Any]
"""A nested dict whose leaves are numpy arrays (ManiSkill's ``env_states`` layout)."""


@dataclass(frozen=True)
class DemoTrajectory:
    """One demonstration: T transitions from the reset seed ``seed``.

    Attributes:
        episode_id: ManiSkill's ``episode_id`` (the HDF5 group is ``traj_<episode_id>``).
        seed: The reset seed that reproduces the initial state (``reset_kwargs.seed``).
        control_mode: Controller the actions belong to (e.g. ``pd_joint_pos``).
        actions: ``float32[T, A]``.
        env_states: Nested dict, every leaf ``[T + 1, ...]``; state k restores with
            ``env.set_state_dict`` (see :meth:`env_state`).
        obs: ``float32[T + 1, D]`` state observations, or None when not recorded.
        success: ``bool[T]`` success after each step, or None when the task defines none.
        reset_kwargs: ManiSkill's ``reset_kwargs`` (``seed``, ``options``).
        rewards: ``float32[T]`` the env's (unshaped) reward of each step, or None.
        terminated: ``bool[T]`` termination after each step, or None.
        optimal_actions: ``bool[T + 1, A]`` A* of each state (discrete actions), or None.
    """

    episode_id: int
    seed: int
    control_mode: str
    actions: NDArray[np.float32]
    env_states: NestedArrays
    obs: NDArray[np.float32] | None = None
    success: NDArray[np.bool_] | None = None
    reset_kwargs: Mapping[str, Any] = field(default_factory=dict)
    rewards: NDArray[np.float32] | None = None
    terminated: NDArray[np.bool_] | None = None
    optimal_actions: NDArray[np.bool_] | None = None

    @property
    def length(self) -> int:
        """T, the number of transitions (the final state index)."""
        return int(self.actions.shape[0])

    @property
    def succeeded(self) -> bool:
        """Whether the demo ends in success (success-at-end)."""
        return bool(self.success[-1]) if self.success is not None and self.length else False

    def env_state(self, k: int) -> NestedArrays:
        """The state dict at index k (0 … T), as ``env.get_state_dict()`` returned it then."""
        if not 0 <= k <= self.length:
            raise IndexError(f"state index must be in [0, {self.length}], got {k}")
        return _index_nested(self.env_states, k)

    def states(self) -> list[NestedArrays]:
        """Every state dict, index 0 … T."""
        return [self.env_state(k) for k in range(self.length + 1)]


@dataclass(frozen=True)
class DemoDataset:
    """A loaded ``.h5`` + ``.json`` pair.

    Attributes:
        h5_path / json_path: The files.
        env_id: ManiSkill task id the demos were recorded on.
        env_kwargs: ``env_info.env_kwargs`` (obs / control mode, backend …).
        max_episode_steps: ``env_info.max_episode_steps`` (may be None).
        source_type / source_desc: How the data was made (e.g. ``motionplanning``).
        trajectories: The demos, in file order.
    """

    h5_path: Path
    json_path: Path
    env_id: str
    env_kwargs: Mapping[str, Any]
    max_episode_steps: int | None
    source_type: str | None
    source_desc: str | None
    trajectories: tuple[DemoTrajectory, ...]

    @property
    def control_modes(self) -> tuple[str, ...]:
        """The distinct control modes of the trajectories."""
        return tuple(sorted({t.control_mode for t in self.trajectories}))

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(t.seed for t in self.trajectories)

    def summary(self) -> dict[str, Any]:
        """Counts and lengths, for ``bidirpen demos info``."""
        lengths = np.array([t.length for t in self.trajectories])
        successes = [t.succeeded for t in self.trajectories]
        first = self.trajectories[0]
        return {
            "file": str(self.h5_path),
            "env_id": self.env_id,
            "source_type": self.source_type,
            "control_modes": list(self.control_modes),
            "obs_mode": self.env_kwargs.get("obs_mode"),
            "num_trajectories": len(self.trajectories),
            "success_rate": float(np.mean(successes)),
            "length_min": int(lengths.min()),
            "length_mean": float(lengths.mean()),
            "length_max": int(lengths.max()),
            "seeds": list(self.seeds),
            "action_dim": int(first.actions.shape[1]),
            "obs_dim": None if first.obs is None else int(first.obs.shape[1]),
            "has_env_states": bool(first.env_states),
        }


def demo_file_pair(path: str | Path) -> tuple[Path, Path]:
    """The ``(.h5, .json)`` pair for ``path`` (either file, or the path without a suffix)."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".h5", ".json") else p
    return stem.with_name(stem.name + ".h5"), stem.with_name(stem.name + ".json")


def load_demos(
    path: str | Path,
    *,
    env_id: str | None = None,
    control_mode: str | None = None,
    require_env_states: bool = True,
    count: int | None = None,
) -> DemoDataset:
    """Load and validate a ManiSkill trajectory pair.

    Args:
        path: The ``.h5`` (or ``.json``) file; its partner must lie beside it.
        env_id: If given, the file must hold demos of this task.
        control_mode: If given, every trajectory must use this controller.
        require_env_states: Require ``env_states`` (needed for reverse resets).
        count: Read only the first ``count`` trajectories (a run's ``env.num_demos``); None:
            all of them.

    Raises:
        DemoFileError: Missing file, key or dataset; inconsistent lengths or shapes; another
            task id or control mode; fewer than ``count`` trajectories. The message names the
            file, the trajectory and the field.
    """
    h5_path, json_path = demo_file_pair(path)
    for p in (h5_path, json_path):
        if not p.is_file():
            raise DemoFileError(f"{p}: file not found (a demo is an .h5 + .json pair)")
    meta = _read_json(json_path)
    env_info = _require(meta, "env_info", dict, json_path)
    file_env_id = _require(env_info, "env_id", str, json_path, "env_info.")
    if env_id is not None and file_env_id != env_id:
        raise DemoFileError(
            f"{json_path}: env_info.env_id is {file_env_id!r}, but demos of {env_id!r} "
            "were asked for"
        )
    env_kwargs = env_info.get("env_kwargs") or {}
    if not isinstance(env_kwargs, dict):
        raise DemoFileError(f"{json_path}: env_info.env_kwargs must be a mapping")
    episodes = _require(meta, "episodes", list, json_path)
    if not episodes:
        raise DemoFileError(f"{json_path}: 'episodes' is empty; the file holds no demos")
    if count is not None:
        if count > len(episodes):
            raise DemoFileError(
                f"{json_path}: env.num_demos = {count}, but the file holds {len(episodes)} "
                "demos; lower env.num_demos or give a file with more demos"
            )
        episodes = episodes[:count]

    import h5py  # deferred: h5py is only needed here

    trajectories: list[DemoTrajectory] = []
    try:
        h5 = h5py.File(h5_path, "r")
    except OSError as err:
        raise DemoFileError(f"{h5_path}: not a readable HDF5 file ({err})") from err
    with h5:
        for i, episode in enumerate(episodes):
            trajectories.append(
                _load_trajectory(h5, h5_path, json_path, i, episode, require_env_states)
            )
    if control_mode is not None:
        wrong = [t.episode_id for t in trajectories if t.control_mode != control_mode]
        if wrong:
            raise DemoFileError(
                f"{json_path}: episodes {wrong} use control_mode "
                f"{trajectories[0].control_mode!r}, but {control_mode!r} is needed; convert them "
                f"with `python -m mani_skill.trajectory.replay_trajectory --traj-path {h5_path} "
                f"-c {control_mode} -o state --save-traj` (or `bidirpen demos generate "
                f"--control-mode {control_mode}`)"
            )
    dims = {t.actions.shape[1] for t in trajectories}
    if len(dims) > 1:
        raise DemoFileError(f"{h5_path}: trajectories have different action dims {sorted(dims)}")
    max_steps = env_info.get("max_episode_steps")
    return DemoDataset(
        h5_path=h5_path,
        json_path=json_path,
        env_id=file_env_id,
        env_kwargs=dict(env_kwargs),
        max_episode_steps=None if max_steps is None else int(max_steps),
        source_type=meta.get("source_type"),
        source_desc=meta.get("source_desc"),
        trajectories=tuple(trajectories),
    )


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DemoFileError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(data, dict):
        raise DemoFileError(f"{path}: the top level must be a JSON object")
    return data


def _require(data: Mapping[str, Any], key: str, kind: type, path: Path, prefix: str = "") -> Any:
    if key not in data:
        raise DemoFileError(f"{path}: missing key {prefix}{key!r}")
    value = data[key]
    if not isinstance(value, kind):
        raise DemoFileError(
            f"{path}: {prefix}{key} must be a {kind.__name__}, got {type(value).__name__}"
        )
    return value


def _episode_seed(episode: Mapping[str, Any]) -> int | None:
    seed = (episode.get("reset_kwargs") or {}).get("seed", episode.get("episode_seed"))
    if isinstance(seed, list) and len(seed) == 1:
        seed = seed[0]
    return None if seed is None else int(seed)


def _load_trajectory(
    h5: Any,
    h5_path: Path,
    json_path: Path,
    index: int,
    episode: Any,
    require_env_states: bool,
) -> DemoTrajectory:
    where = f"{json_path}: episodes[{index}]"
    if not isinstance(episode, dict):
        raise DemoFileError(f"{where} must be an object")
    missing = [k for k in REQUIRED_EPISODE_KEYS if k not in episode]
    if missing:
        raise DemoFileError(f"{where}: missing key(s) {missing}")
    episode_id = int(episode["episode_id"])
    seed = _episode_seed(episode)
    if seed is None:
        raise DemoFileError(f"{where}: no reset seed (reset_kwargs.seed or episode_seed)")
    T = int(episode["elapsed_steps"])
    group_name = f"traj_{episode_id}"
    if group_name not in h5:
        raise DemoFileError(f"{h5_path}: group {group_name!r} (episode_id {episode_id}) is missing")
    group = h5[group_name]
    here = f"{h5_path}: {group_name}"
    if "actions" not in group:
        raise DemoFileError(f"{here}: dataset 'actions' is missing")
    actions = np.asarray(group["actions"][()], dtype=np.float32)
    if actions.ndim != 2 or actions.shape[0] != T:
        raise DemoFileError(
            f"{here}/actions has shape {actions.shape}, expected [elapsed_steps={T}, action_dim]"
        )
    env_states: NestedArrays = {}
    if "env_states" in group:
        env_states = _read_nested(group["env_states"])
        for name, leaf in _leaves(env_states):
            if leaf.shape[0] != T + 1:
                raise DemoFileError(
                    f"{here}/env_states/{name} has {leaf.shape[0]} entries, expected "
                    f"elapsed_steps + 1 = {T + 1}"
                )
    elif require_env_states:
        raise DemoFileError(f"{here}: 'env_states' is missing (needed to reset to demo states)")
    obs = None
    if "obs" in group and not isinstance(group["obs"], type(group)):
        obs = np.asarray(group["obs"][()], dtype=np.float32)
        if obs.shape[0] != T + 1:
            raise DemoFileError(f"{here}/obs has {obs.shape[0]} entries, expected {T + 1}")
    success = _per_step(group, here, "success", bool, T)
    optimal = None
    if "optimal_actions" in group:
        optimal = np.asarray(group["optimal_actions"][()], dtype=bool)
        if optimal.ndim != 2 or optimal.shape[0] != T + 1:
            raise DemoFileError(
                f"{here}/optimal_actions has shape {optimal.shape}, expected [{T + 1}, num_actions]"
            )
    return DemoTrajectory(
        episode_id=episode_id,
        seed=seed,
        control_mode=str(episode["control_mode"]),
        actions=actions,
        env_states=env_states,
        obs=obs,
        success=success,
        reset_kwargs=dict(episode.get("reset_kwargs") or {}),
        rewards=_per_step(group, here, "rewards", np.float32, T),
        terminated=_per_step(group, here, "terminated", bool, T),
        optimal_actions=optimal,
    )


def _per_step(group: Any, here: str, name: str, dtype: Any, T: int) -> NDArray[Any] | None:
    """The optional per-transition dataset ``name`` (shape ``[T]``), or None when absent."""
    if name not in group:
        return None
    values = np.asarray(group[name][()], dtype=dtype)
    if values.shape != (T,):
        raise DemoFileError(f"{here}/{name} has shape {values.shape}, expected ({T},)")
    return values


def _read_nested(group: Any) -> NestedArrays:
    out: NestedArrays = {}
    for key, item in group.items():
        out[key] = _read_nested(item) if hasattr(item, "items") else np.asarray(item[()])
    return out


def _leaves(tree: NestedArrays, prefix: str = "") -> list[tuple[str, NDArray[Any]]]:
    found: list[tuple[str, NDArray[Any]]] = []
    for key, value in tree.items():
        if isinstance(value, dict):
            found.extend(_leaves(value, f"{prefix}{key}/"))
        else:
            found.append((f"{prefix}{key}", value))
    return found


def _index_nested(tree: NestedArrays, k: int) -> NestedArrays:
    return {
        key: _index_nested(value, k) if isinstance(value, dict) else value[k]
        for key, value in tree.items()
    }
