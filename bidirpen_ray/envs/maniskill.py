"""ManiSkill3 tasks (the paper's benchmark, §V) as plain single-env gymnasium envs for RLlib.

:class:`ManiSkillEnv` builds one ManiSkill3 task (any registered task id) with one parallel env
and presents it the way RLlib's single-agent EnvRunners expect: ``float32`` numpy observations
(ManiSkill's flattened ``state``), numpy actions, Python ``float`` rewards and ``bool``
termination flags. On the CPU backend the numpy conversion is ManiSkill's own
:class:`~mani_skill.utils.wrappers.gymnasium.CPUGymWrapper`; the GPU backend (one env, only when
CUDA exists) is converted here.

Every ``reset``/``step`` info follows the contract of :mod:`bidirpen_ray.info_keys`:

* ``info["success"]``: ``bool``, ManiSkill's ``success`` of the current state;
* ``info["is_reverse"]``: ``False`` (reverse episodes are started by
  :class:`bidirpen_ray.curriculum.reset_wrapper.CurriculumResetWrapper`, which overrides it);
* ``info["elapsed_steps"]``: ``int``, steps taken in this episode;
* ``info["position"]``: ``float64[F]``, the deviation features φ(s) named by
  ``deviation_features``, concatenated in the given order (see :data:`DEVIATION_FEATURES`).

Rewards: ``reward_mode="sparse"`` gives ``1.0`` on a success step and ``0.0`` otherwise (ManiSkill
itself is then asked for no reward at all, so nothing dense is computed); ``"dense"`` passes
ManiSkill's dense reward through. Episodes terminate on success (and on ManiSkill's ``fail`` for
tasks that define one) and truncate at ``max_episode_steps`` (the task's registered default when
``None``). With ``terminate_on_success=False`` only ``fail`` terminates: the episode runs to its
time limit (the infinite-horizon reading ManiSkill's vector env offers as
``ignore_terminations``). Why: ManiSkill's dense reward pays the most *per step* on a success
step, so with termination on success and a discount, staying next to the goal can be worth more
than reaching it (:func:`success_terminates`).

ManiSkill needs a Vulkan device even for state observations; on a machine without a GPU that is
software Vulkan (lavapipe, Mesa >= 23). Construction turns SAPIEN's Vulkan error into a
:class:`~bidirpen_ray.envs.vulkan.VulkanUnavailableError` that names the command installing it.

``mani_skill`` is imported only when an env is built, so importing this module is cheap and
works without the ``[maniskill]`` extra (:mod:`bidirpen_ray.envs.maniskill_extra`); building an
env without it raises :class:`~bidirpen_ray.envs.maniskill_extra.ManiSkillNotInstalledError`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final, Literal, SupportsFloat, TypeAlias

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bidirpen_ray import info_keys
from bidirpen_ray.envs.demo_state_env import DEMO_STATE_OPTION
from bidirpen_ray.envs.maniskill_extra import require_maniskill
from bidirpen_ray.envs.vulkan import explain_vulkan_errors

logger = logging.getLogger(__name__)

RewardMode: TypeAlias = Literal["sparse", "dense"]
REWARD_MODES: Final[tuple[str, ...]] = ("sparse", "dense")
SimBackend: TypeAlias = Literal["cpu", "gpu"]
SIM_BACKENDS: Final[tuple[str, ...]] = ("cpu", "gpu")

FeatureGetter: TypeAlias = Callable[[Any], Any]
"""Reads one deviation feature from the unwrapped ManiSkill env: a tensor ``[1, d]`` or ``[d]``."""


class EntityPosition:
    """A deviation feature that is the world position of one ManiSkill actor or link.

    Calling it gives ManiSkill's batched ``struct.pose.p`` (a tensor ``[N, 3]``; any simulator).
    :meth:`read_cpu` reads the same float32 values from the one SAPIEN entity behind the struct
    on the CPU simulator (one sub-env): ManiSkill's ``Actor.pose`` / ``Link.pose`` build a
    batched ``Pose`` of torch tensors from exactly that entity pose, which made φ(s) cost
    ~0.13 ms of a ~2.7 ms PickCube step; the direct read takes ~0.006 ms (docs/benchmarks.md,
    "ManiSkill3 env throughput", paragraph "φ(s) reads").
    ``tests/integration/test_maniskill_env.py`` checks the two agree on every such feature of
    every task. ``_objs`` is ManiSkill's list of the struct's SAPIEN objects (one per sub-env):
    an internal of the pinned ManiSkill version.

    Args:
        struct: Reads the ManiSkill ``Actor`` or ``Link`` from the unwrapped env.
    """

    def __init__(self, struct: Callable[[Any], Any]) -> None:
        self._struct = struct

    def __call__(self, env: Any) -> Any:
        return self._struct(env).pose.p

    def read_cpu(self, env: Any) -> NDArray[np.float32]:
        from mani_skill.utils.structs import Link

        struct = self._struct(env)
        entity = struct._objs[0]
        # As ManiSkill's own CPU branches: a link's pose is its component's entity pose.
        pose = entity.entity_pose if isinstance(struct, Link) else entity.pose
        return np.asarray(pose.p, dtype=np.float32)


def _qpos(env: Any) -> Any:
    return env.agent.robot.get_qpos()


GENERIC_FEATURES: Final[Mapping[str, FeatureGetter]] = {
    "tcp_pos": EntityPosition(lambda env: env.agent.tcp),
    "qpos": _qpos,
}
"""Features of the robot itself, offered for every task (``tcp_pos`` needs an agent with a TCP)."""

DEVIATION_FEATURES: Final[Mapping[str, Mapping[str, FeatureGetter]]] = {
    "PickCube-v1": {
        "obj_pos": EntityPosition(lambda env: env.cube),
        "goal_pos": EntityPosition(lambda env: env.goal_site),
    },
    "PushCube-v1": {
        "obj_pos": EntityPosition(lambda env: env.obj),
        "goal_pos": EntityPosition(lambda env: env.goal_region),
    },
    "StackCube-v1": {
        "cubeA_pos": EntityPosition(lambda env: env.cubeA),
        "cubeB_pos": EntityPosition(lambda env: env.cubeB),
    },
    "PegInsertionSide-v1": {
        "peg_pos": EntityPosition(lambda env: env.peg),
        "peg_head_pos": lambda env: env.peg_head_pos,
        "hole_pos": lambda env: env.box_hole_pose.p,
        "goal_pos": lambda env: env.goal_pose.p,
    },
}
"""Task-specific deviation features (world-frame positions, 3 values each), by task id.

Every task also offers :data:`GENERIC_FEATURES` (``tcp_pos``: 3 values, ``qpos``: the robot's
joint positions). A task not listed here has the generic ones only.
"""

DEFAULT_DEVIATION_FEATURES: Final[Mapping[str, tuple[str, ...]]] = {
    "PickCube-v1": ("tcp_pos", "obj_pos"),
    "PushCube-v1": ("tcp_pos", "obj_pos"),
    "StackCube-v1": ("tcp_pos", "cubeA_pos"),
    "PegInsertionSide-v1": ("tcp_pos", "peg_head_pos"),
}
"""Features used when ``deviation_features`` is None; other tasks default to ``("tcp_pos",)``."""


def feature_table(task_id: str) -> dict[str, FeatureGetter]:
    """All deviation features of ``task_id``: the generic ones plus the task's own."""
    return {**GENERIC_FEATURES, **DEVIATION_FEATURES.get(task_id, {})}


def resolve_features(task_id: str, names: Sequence[str] | None) -> tuple[str, ...]:
    """Validate feature names for ``task_id``; ``None`` gives the task's defaults.

    Raises:
        ValueError: A name the task does not offer (the message lists the valid ones), a
            duplicate, or a bare string instead of a list of names.
    """
    if names is None:
        return DEFAULT_DEVIATION_FEATURES.get(task_id, ("tcp_pos",))
    if isinstance(names, str):
        raise ValueError(f"deviation_features must be a list of names, got the string {names!r}")
    table = feature_table(task_id)
    resolved = tuple(str(n) for n in names)
    unknown = [n for n in resolved if n not in table]
    if unknown:
        raise ValueError(
            f"unknown deviation feature(s) {unknown} for {task_id!r}; valid: {sorted(table)}"
        )
    if len(set(resolved)) != len(resolved):
        raise ValueError(f"deviation_features has duplicates: {list(resolved)}")
    return resolved


def _to_numpy(value: Any) -> Any:
    """Tensors (and dicts of them) to numpy, leaving numpy and Python values alone."""
    if isinstance(value, dict):
        return {k: _to_numpy(v) for k, v in value.items()}
    if hasattr(value, "detach"):
        return value.detach().cpu().numpy()
    return value


def _unbatch(value: Any) -> Any:
    """Drop the leading batch axis of length 1 (GPU backend with one env)."""
    if isinstance(value, dict):
        return {k: _unbatch(v) for k, v in value.items()}
    if isinstance(value, np.ndarray) and value.ndim > 0 and value.shape[0] == 1:
        return value[0]
    return value


def _scalar(value: Any) -> Any:
    """0-d arrays to Python scalars; other arrays stay arrays."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return value.item()
    if isinstance(value, np.generic):
        return value.item()
    return value


#: ManiSkill reset-info entries that say nothing about the state (dropped from the contract).
_NON_STATE_INFO: Final = frozenset({"reconfigure"})


def contract_info(
    raw: Mapping[str, Any], *, elapsed_steps: int, position: NDArray[np.float64]
) -> dict[str, Any]:
    """One env's info under the :mod:`bidirpen_ray.info_keys` contract, from ManiSkill's own
    (numpy, unbatched) info: its entries as Python scalars, plus ``success``, ``is_reverse``
    (``False``), ``elapsed_steps`` and φ(s) as ``position``. The single-env adapter and the
    batched one (:mod:`bidirpen_ray.envs.batched`) both build their infos here."""
    info = {k: _scalar(v) for k, v in raw.items() if k not in _NON_STATE_INFO}
    info[info_keys.SUCCESS] = bool(info.get(info_keys.MANISKILL_SUCCESS, False))
    info[info_keys.IS_REVERSE] = False
    info[info_keys.ELAPSED_STEPS] = int(elapsed_steps)
    info[info_keys.POSITION] = position
    return info


def success_terminates(
    terminated: Any, info: Mapping[str, Any], *, terminate_on_success: bool
) -> Any:
    """The episode's termination flag(s): ManiSkill's own (success or fail) with
    ``terminate_on_success``, else ``fail`` alone. Works on numpy or torch, scalar or batched."""
    if terminate_on_success:
        return terminated
    fail = info.get("fail")
    if fail is None:
        # A task without a fail condition never terminates: False in ``terminated``'s own
        # type and shape (a numpy / torch bool array, or a bool).
        return terminated & False
    return fail


def _cuda_available() -> bool:
    import torch

    return bool(torch.cuda.is_available())


def _maniskill_tasks() -> Mapping[str, Any]:
    """ManiSkill's task table (``REGISTERED_ENVS``), importing its tasks on first use.

    Tasks are built from this table rather than through ``gymnasium.make``, so the adapter does
    not depend on what gymnasium's registry holds under ManiSkill's ids.

    Raises:
        ManiSkillNotInstalledError: The ``[maniskill]`` extra is not installed.
    """
    import warnings

    require_maniskill("ManiSkill3's task table")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Overriding environment")
        import mani_skill.envs  # noqa: F401  (registers the ManiSkill tasks)
    from mani_skill.utils.registration import REGISTERED_ENVS

    return REGISTERED_ENVS


def maniskill_task_ids() -> frozenset[str]:
    """Every task id ManiSkill3 registers (imports ManiSkill's tasks)."""
    return frozenset(_maniskill_tasks())


def make_task(
    task_id: str,
    *,
    max_episode_steps: int | None,
    reward_mode: RewardMode,
    control_mode: str,
    sim_backend: SimBackend,
    num_envs: int,
    render_mode: str | None = None,
    **maniskill_kwargs: Any,
) -> tuple[Any, int | None]:
    """ManiSkill's ``BaseEnv`` for ``task_id`` with ``num_envs`` parallel envs, state
    observations, and its time limit (the task's registered default when ``None``).

    Raises:
        ValueError: A task id ManiSkill does not know.
        VulkanUnavailableError: SAPIEN cannot create a Vulkan device.
        ManiSkillNotInstalledError: The ``[maniskill]`` extra is not installed.
    """
    require_maniskill(f"ManiSkill task {task_id}")
    registered = _maniskill_tasks()
    if task_id not in registered:
        raise ValueError(f"unknown ManiSkill task {task_id!r}; e.g. {sorted(DEVIATION_FEATURES)}")
    if max_episode_steps is None:
        max_episode_steps = registered[task_id].max_episode_steps
    limit = None if max_episode_steps is None else int(max_episode_steps)
    make_kwargs: dict[str, Any] = {
        "obs_mode": "state",
        "control_mode": control_mode,
        # Sparse reward is read from `success` here; asking ManiSkill for none skips its
        # reward computation entirely.
        "reward_mode": "dense" if reward_mode == "dense" else "none",
        "sim_backend": sim_backend,
        "render_mode": render_mode,
        "num_envs": num_envs,
        **maniskill_kwargs,
    }
    if "render_backend" not in maniskill_kwargs and not _cuda_available():
        # ManiSkill asks for a CUDA render device first and warns on every build when
        # there is none; lavapipe (software Vulkan) is what renders here anyway.
        make_kwargs["render_backend"] = "cpu"
    # Built from ManiSkill's own task table, not through gymnasium's registry: once this
    # project registers the same ids for this adapter, gym.make would recurse.
    with explain_vulkan_errors():
        base = registered[task_id].make(**make_kwargs)
    return base, limit


class ManiSkillEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """One ManiSkill3 task as a single, unbatched gymnasium env.

    Implements :class:`~bidirpen_ray.envs.demo_state_env.DemoStateEnv` (``task_id``,
    ``control_mode``, :meth:`reset_to_state` / the ``demo_state`` reset option,
    :meth:`demo_features`), so the curriculum wrapper starts episodes in demo states (§III.C).

    Args:
        task_id: A ManiSkill3 task id, e.g. ``"PickCube-v1"``.
        max_episode_steps: Truncation horizon; ``None`` keeps the task's registered default.
        reward_mode: ``"sparse"`` (1.0 on a success step, else 0.0) or ``"dense"``
            (ManiSkill's dense reward).
        control_mode: ManiSkill controller, ``"pd_joint_delta_pos"`` by default.
        sim_backend: ``"cpu"`` (default) or ``"gpu"`` (only when CUDA is available).
        deviation_features: Names from :func:`feature_table` reported, concatenated, as
            ``info["position"]``; ``None`` gives :data:`DEFAULT_DEVIATION_FEATURES`.
        render_mode: Passed to ManiSkill (``None``: no rendering).
        terminate_on_success: End the episode on success (default); ``False``: only ManiSkill's
            ``fail`` ends it before the time limit (:func:`success_terminates`).
        **maniskill_kwargs: Further kwargs for ``gymnasium.make(task_id, ...)`` (e.g.
            ``robot_uids``); ``obs_mode`` is always ``"state"`` and ``num_envs`` always 1.

    Raises:
        ValueError: Bad ``reward_mode``/``sim_backend``, ``"gpu"`` without CUDA, unknown
            deviation feature, or a task id ManiSkill does not know.
        VulkanUnavailableError: SAPIEN cannot create a Vulkan device (the message names the
            command that installs software Vulkan).
        ManiSkillNotInstalledError: The ``[maniskill]`` extra is not installed (the message
            names the command that installs it).

    Example:
        >>> env = ManiSkillEnv("PickCube-v1", deviation_features=["tcp_pos", "goal_pos"])
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, obs.dtype, info["position"].shape
        ((42,), dtype('float32'), (6,))
    """

    # Not ClassVar: gym.Env declares ``metadata`` as an instance attribute (as in grid_maze).
    metadata: dict[str, Any] = {"render_modes": ["rgb_array", "human", "sensors", "all"]}  # noqa: RUF012

    def __init__(
        self,
        task_id: str = "PickCube-v1",
        *,
        max_episode_steps: int | None = None,
        reward_mode: RewardMode = "sparse",
        control_mode: str = "pd_joint_delta_pos",
        sim_backend: SimBackend = "cpu",
        deviation_features: Sequence[str] | None = None,
        render_mode: str | None = None,
        terminate_on_success: bool = True,
        **maniskill_kwargs: Any,
    ) -> None:
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {REWARD_MODES}, got {reward_mode!r}")
        if sim_backend not in SIM_BACKENDS:
            raise ValueError(f"sim_backend must be one of {SIM_BACKENDS}, got {sim_backend!r}")
        if max_episode_steps is not None and int(max_episode_steps) <= 0:
            raise ValueError(f"max_episode_steps must be positive, got {max_episode_steps}")
        for fixed in ("obs_mode", "num_envs"):
            if fixed in maniskill_kwargs:
                raise ValueError(f"{fixed!r} is fixed by ManiSkillEnv and cannot be passed")
        if sim_backend == "gpu" and not _cuda_available():
            raise ValueError(
                "env.sim_backend: gpu needs CUDA (torch.cuda.is_available() is False here); use "
                "env.sim_backend: cpu"
            )
        self.task_id = task_id
        self.reward_mode: RewardMode = reward_mode
        self.control_mode = control_mode
        self.sim_backend: SimBackend = sim_backend
        self.feature_names: tuple[str, ...] = resolve_features(task_id, deviation_features)
        self.render_mode = render_mode
        self.terminate_on_success = bool(terminate_on_success)

        base, self.max_episode_steps = make_task(
            task_id,
            max_episode_steps=max_episode_steps,
            reward_mode=reward_mode,
            control_mode=control_mode,
            sim_backend=sim_backend,
            num_envs=1,
            render_mode=render_mode,
            **maniskill_kwargs,
        )
        from mani_skill.utils.registration import TimeLimitWrapper

        inner: gym.Env[Any, Any] = TimeLimitWrapper(base, self.max_episode_steps)
        if sim_backend == "cpu":
            from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

            inner = CPUGymWrapper(inner)
        self._env = inner
        self._base: Any = base
        self._getters = [feature_table(task_id)[n] for n in self.feature_names]
        # The CPU simulator's direct entity reads, chosen once (φ(s) runs every step).
        self._cpu_entity_reads = [
            getter.read_cpu if sim_backend == "cpu" and isinstance(getter, EntityPosition) else None
            for getter in self._getters
        ]

        obs_space = self._base.single_observation_space
        act_space = self._base.single_action_space
        if not isinstance(obs_space, spaces.Box) or not isinstance(act_space, spaces.Box):
            raise ValueError(
                f"{task_id}: expected Box observation and action spaces, got "
                f"{obs_space} and {act_space}"
            )
        self.observation_space = spaces.Box(
            low=np.asarray(obs_space.low, dtype=np.float32),
            high=np.asarray(obs_space.high, dtype=np.float32),
            shape=obs_space.shape,
            dtype=np.float32,
        )
        self.action_space = spaces.Box(
            low=np.asarray(act_space.low, dtype=np.float32),
            high=np.asarray(act_space.high, dtype=np.float32),
            shape=act_space.shape,
            dtype=np.float32,
        )
        self._obs_shape: tuple[int, ...] = tuple(obs_space.shape)
        self._act_shape: tuple[int, ...] = tuple(act_space.shape)
        # Resolve the features once now (ManiSkill has reset the env while building it), so a
        # task without one of them fails at construction.
        try:
            dims = [self._read_feature(g).shape[0] for g in self._getters]
        except AttributeError as err:
            self._env.close()
            raise ValueError(
                f"{task_id}: a deviation feature in {list(self.feature_names)} does not exist on "
                f"this task ({err})"
            ) from err
        self.feature_dims: tuple[int, ...] = tuple(dims)
        logger.debug(
            "built %s (%s, %s backend), obs %s, action %s, features %s",
            task_id,
            control_mode,
            sim_backend,
            self.observation_space.shape,
            self.action_space.shape,
            dict(zip(self.feature_names, self.feature_dims, strict=True)),
        )

    # ------------------------------------------------------------------ helpers

    @property
    def base_env(self) -> Any:
        """The unwrapped ManiSkill ``BaseEnv`` (actors, agent, scene)."""
        return self._base

    def _read_feature(self, getter: FeatureGetter) -> NDArray[np.float64]:
        value = _to_numpy(getter(self._base))
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 2:
            arr = arr[0]
        return arr.reshape(-1)

    def position(self) -> NDArray[np.float64]:
        """φ(s): the deviation features of the current state, ``float64[F]``."""
        if not self._getters:
            return np.zeros(0, dtype=np.float64)
        return np.concatenate(
            [
                self._read_feature(getter)
                if direct is None
                else direct(self._base).astype(np.float64)
                for getter, direct in zip(self._getters, self._cpu_entity_reads, strict=True)
            ]
        )

    def _convert(self, value: Any) -> Any:
        value = _to_numpy(value)
        return _unbatch(value) if self.sim_backend == "gpu" else value

    def _obs(self, obs: Any) -> NDArray[np.float32]:
        return np.asarray(self._convert(obs), dtype=np.float32).reshape(self._obs_shape)

    def _info(self, raw: Mapping[str, Any]) -> dict[str, Any]:
        return contract_info(
            self._convert(dict(raw)),
            elapsed_steps=int(self._base.elapsed_steps.reshape(-1)[0].item()),
            position=self.position(),
        )

    # ------------------------------------------------------------------ gym API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """ManiSkill's reset; ``options[DEMO_STATE_OPTION]`` restores a demo state after it
        (:meth:`reset_to_state`); the other options go to ManiSkill."""
        options = dict(options or {})
        demo_state = options.pop(DEMO_STATE_OPTION, None)
        super().reset(seed=seed)
        obs, info = self._env.reset(seed=seed, options=options or None)
        if demo_state is None:
            return self._obs(obs), self._info(info)
        from mani_skill.utils import common

        self._base.set_state_dict(common.batch(dict(demo_state)))
        obs = _unbatch(_to_numpy(self._base.get_obs()))
        raw_info = _unbatch(_to_numpy(self._base.get_info()))
        return self._obs(obs), self._info(raw_info)

    def step(
        self, action: Any
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        act = np.asarray(action, dtype=np.float32).reshape(self._act_shape)
        if self.sim_backend == "gpu":
            import torch

            act_in: Any = torch.as_tensor(act[None], device=self._base.device)
        else:
            act_in = act
        obs, reward, terminated, truncated, raw_info = self._env.step(act_in)
        info = self._info(raw_info)
        success = info[info_keys.SUCCESS]
        if self.reward_mode == "sparse":
            rew = 1.0 if success else 0.0
        else:
            rew = float(np.asarray(self._convert(reward)).reshape(-1)[0])
        term = bool(
            success_terminates(
                np.asarray(self._convert(terminated)).reshape(-1)[0] or success,
                info,
                terminate_on_success=self.terminate_on_success,
            )
        )
        trunc = bool(np.asarray(self._convert(truncated)).reshape(-1)[0])
        return self._obs(obs), rew, term, trunc, info

    def episode_seed(self) -> int | None:
        """The reset seed of the current episode (ManiSkill draws one when reset gets none)."""
        seed = getattr(self._base, "_episode_seed", None)
        if seed is None:
            return None
        arr = np.asarray(_to_numpy(seed)).reshape(-1)
        return int(arr[0]) if arr.size else None

    def reset_to_state(
        self, seed: int, state: Mapping[str, Any]
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset with ``seed`` (scene, goal), then restore ``state`` (a demo's ``env_states[k]``).

        The episode starts there: elapsed steps are 0 and the time limit counts from here.
        ManiSkill's contact-derived observation entries (PickCube's ``is_grasped``) are computed
        from the last simulation step's contacts, so they describe the restored state only
        after the first step; every other entry equals the demo's observation at k.
        """
        return self.reset(seed=seed, options={DEMO_STATE_OPTION: state})

    def demo_features(self, seed: int, states: Sequence[Mapping[str, Any]]) -> NDArray[np.float64]:
        """φ(s*_k) of one demo's states: reset with its ``seed``, restore each state, read φ.

        Returns ``float64[len(states), F]``, the features ``info["position"]`` reports.
        """
        from mani_skill.utils import common

        self.reset(seed=seed)
        rows = []
        for state in states:
            self._base.set_state_dict(common.batch(dict(state)))
            rows.append(self.position())
        return np.stack(rows) if rows else np.zeros((0, sum(self.feature_dims)))

    def demo_rewards(
        self, seed: int, states: Sequence[Mapping[str, Any]], actions: NDArray[np.float32]
    ) -> NDArray[np.float64]:
        """This env's own reward (its ``reward_mode``) of each demo transition
        (s*_k, a*_k, s*_k+1), ``float64[T]``.

        For every k < T: reset with the demo's ``seed`` (scene, goal), restore ``states[k]``
        (:meth:`reset_to_state`) and step ``actions[k]``, so the simulator computes the
        transition's contacts (PickCube's grasp); then restore the recorded ``states[k + 1]`` and
        evaluate the reward there. Reading it on the recorded next state rather than on the
        stepped one keeps it consistent with the file's ``success``: a step from a restored
        state can land on the other side of the goal's boundary (measured on a PushCube demo:
        success one step before the recording's).
        """
        import torch
        from mani_skill.utils import common

        base = self._base
        rewards = np.zeros(len(actions), dtype=np.float64)
        for k, action in enumerate(actions):
            self.reset_to_state(seed, states[k])
            self.step(action)
            base.set_state_dict(common.batch(dict(states[k + 1])))
            info = base.get_info()
            act = torch.as_tensor(np.asarray(action, dtype=np.float32)[None], device=base.device)
            reward = base.get_reward(obs=base.get_obs(info), action=act, info=info)
            rewards[k] = float(np.asarray(_to_numpy(reward)).reshape(-1)[0])
        return rewards

    def render(self) -> Any:
        return self._convert(self._env.render())

    def close(self) -> None:
        self._env.close()
