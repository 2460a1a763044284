"""ManiSkill3 sub-envs simulated together: the batch sources of the batched env (§V).

ManiSkill's reason to exist is its GPU-parallel simulator: one process steps thousands of envs.
A :class:`BatchSource` is N sub-envs of one task, stepped together and reset a few at a time
(partial resets); :class:`~bidirpen_ray.runtime.batched_env.BatchedManiSkillEnv` turns one into
the NEXT_STEP vector env RLlib's EnvRunner expects, with the curriculum and the penalty per
sub-env. Two sources:

* :class:`ManiSkillBatchSource`: one ManiSkill env with ``num_envs`` parallel sub-envs (the GPU
  simulator; on the CPU simulator ManiSkill allows one), stepped through ``ManiSkillVectorEnv``
  with ManiSkill's own autoreset off (the adapter issues the resets). Observations, rewards,
  flags, ManiSkill's info entries and φ(s) leave the device **once per step, as one tensor**;
  partial resets use ManiSkill's ``env_idx``, demo states its ``set_state_dict(env_idx=...)``.
* :class:`SyncVectorSource`: gymnasium's ``SyncVectorEnv`` of CPU
  :class:`~bidirpen_ray.envs.maniskill.ManiSkillEnv` in ``AutoresetMode.SAME_STEP`` (the
  convention of ``ManiSkillVectorEnv``), read through its ``final_obs`` / ``final_info``. Real
  simulators on any machine: the tests drive the adapter through it without a GPU. It is a test
  path, not a fast one: SAME_STEP resets a finished sub-env at once, and the adapter resets it
  again, with the curriculum's start, on the next step.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from numpy.typing import NDArray

from bidirpen_ray.envs.demo_state_env import DEMO_STATE_OPTION
from bidirpen_ray.envs.maniskill import (
    ManiSkillEnv,
    RewardMode,
    SimBackend,
    _cuda_available,
    contract_info,
    feature_table,
    make_task,
    resolve_features,
    success_terminates,
)

logger = logging.getLogger(__name__)


@dataclass
class SubEnvStep:
    """One step of every sub-env; a finished sub-env reports its *final* observation and info."""

    obs: NDArray[np.float32]
    rewards: NDArray[np.float64]
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]
    infos: list[dict[str, Any]]


class BatchSource(Protocol):
    """N simulated sub-envs of one task, stepped together, reset a few at a time."""

    num_envs: int
    task_id: str
    control_mode: str
    single_observation_space: spaces.Box
    single_action_space: spaces.Box

    def step(self, actions: NDArray[np.float32], held: NDArray[np.bool_]) -> SubEnvStep:
        """Step the sub-envs with ``actions`` ``[N, A]``; none is reset here.

        ``held`` marks the sub-envs the adapter resets right after this step (they finished on
        the previous one): their rows are ignored, and a source that can leave them unstepped
        does, because a step taken before a reset changes PhysX's contact caches and with them
        the next episode's first steps.
        """
        ...

    def reset(
        self,
        env_idx: Sequence[int],
        seeds: Sequence[int | None],
        states: Sequence[Mapping[str, Any] | None],
    ) -> tuple[NDArray[np.float32], list[dict[str, Any]]]:
        """Reset the sub-envs ``env_idx``: sub-env ``env_idx[j]`` with ``seeds[j]`` (``None``:
        the simulator draws one), then into ``states[j]`` if given (a demo's env state).
        Returns their observations ``[len(env_idx), D]`` and infos, in that order."""
        ...

    def demo_features(self, seed: int, states: Sequence[Mapping[str, Any]]) -> NDArray[np.float64]:
        """φ(s) of each of ``states`` (one demo, reset seed ``seed``), ``[len(states), F]``."""
        ...

    def close(self) -> None: ...


@functools.cache
def _numpy_dtype(dtype: Any) -> np.dtype[Any]:
    """numpy's dtype for a torch dtype (looked up once per dtype, not per step)."""
    import torch

    return torch.empty((), dtype=dtype).numpy().dtype


def _stack_states(states: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Demo env states (nested dicts of arrays) stacked along a new leading sub-env axis."""
    first = states[0]
    out: dict[str, Any] = {}
    for key, value in first.items():
        if isinstance(value, Mapping):
            out[key] = _stack_states([s[key] for s in states])
        else:
            out[key] = np.stack([np.asarray(s[key]) for s in states])
    return out


class ManiSkillBatchSource:
    """One ManiSkill task with ``num_envs`` parallel sub-envs (GPU simulator; CPU: one).

    Args:
        task_id: A ManiSkill3 task id.
        num_envs: Parallel sub-envs; more than one needs ``sim_backend: gpu``.
        max_episode_steps: Truncation horizon; ``None`` keeps the task's registered default.
        reward_mode: ``"sparse"`` (1.0 on a success step) or ``"dense"``.
        control_mode: ManiSkill controller.
        sim_backend: ``"gpu"`` (needs CUDA) or ``"cpu"`` (``num_envs`` 1).
        deviation_features: φ(s) names, as for :class:`~bidirpen_ray.envs.maniskill.ManiSkillEnv`.
        terminate_on_success: As for :class:`~bidirpen_ray.envs.maniskill.ManiSkillEnv`.
        **maniskill_kwargs: Further kwargs for the ManiSkill task.

    Raises:
        ValueError: ``num_envs`` > 1 on the CPU simulator (ManiSkill refuses it), the GPU
            simulator without CUDA, or a bad task / feature / mode.
    """

    def __init__(
        self,
        task_id: str,
        *,
        num_envs: int,
        max_episode_steps: int | None = None,
        reward_mode: RewardMode = "sparse",
        control_mode: str = "pd_joint_delta_pos",
        sim_backend: SimBackend = "gpu",
        deviation_features: Sequence[str] | None = None,
        terminate_on_success: bool = True,
        **maniskill_kwargs: Any,
    ) -> None:
        check_batched_layout(sim_backend, num_envs)
        if sim_backend == "gpu":
            require_cuda("env.sim_backend: gpu")
        self.num_envs = int(num_envs)
        self.task_id = task_id
        self.control_mode = control_mode
        self.reward_mode = reward_mode
        self.terminate_on_success = bool(terminate_on_success)
        self.feature_names = resolve_features(task_id, deviation_features)
        self._getters = [feature_table(task_id)[n] for n in self.feature_names]
        base, self.max_episode_steps = make_task(
            task_id,
            max_episode_steps=max_episode_steps,
            reward_mode=reward_mode,
            control_mode=control_mode,
            sim_backend=sim_backend,
            num_envs=self.num_envs,
            **maniskill_kwargs,
        )
        from mani_skill.utils.registration import TimeLimitWrapper
        from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

        self._base: Any = base
        # ManiSkill's autoreset off: the adapter resets finished sub-envs itself, with the
        # curriculum's starts, one step later (NEXT_STEP).
        self._vec = ManiSkillVectorEnv(
            TimeLimitWrapper(base, self.max_episode_steps), auto_reset=False
        )
        self.device = base.device
        self.single_observation_space = _float32_box(base.single_observation_space)
        self.single_action_space = _float32_box(base.single_action_space)

    # -- the one device-to-host copy per step ---------------------------------------------
    def _gather(self, raw_info: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
        """Every ``[N]`` / ``[N, d]`` tensor of ``extra`` and ``raw_info`` (plus φ(s)) copied to
        the host in one transfer, returned as numpy arrays of their own dtypes."""
        import torch

        columns: list[tuple[str, Any]] = [*extra.items()]
        columns += [(f"info/{k}", v) for k, v in raw_info.items() if torch.is_tensor(v)]
        columns.append(("position", self._position()))
        flat, layout = [], []
        for name, tensor in columns:
            two_d = tensor.reshape(self.num_envs, -1)
            layout.append((name, two_d.shape[1], tensor.dtype, tensor.dim()))
            flat.append(two_d.to(torch.float64))
        host = torch.cat(flat, dim=1).cpu().numpy()
        out: dict[str, Any] = {}
        col = 0
        for name, width, dtype, dim in layout:
            block = host[:, col : col + width]
            col += width
            value = block.astype(_numpy_dtype(dtype))
            out[name] = value if dim > 1 else value[:, 0]
        return out

    def _position(self) -> Any:
        import torch

        if not self._getters:
            return torch.zeros((self.num_envs, 0), device=self.device)
        parts = [g(self._base).reshape(self.num_envs, -1).to(torch.float64) for g in self._getters]
        return torch.cat(parts, dim=1)

    def _infos(self, host: Mapping[str, Any], rows: Sequence[int]) -> list[dict[str, Any]]:
        keys = [k for k in host if k.startswith("info/")]
        infos = []
        for i in rows:
            raw = {k[len("info/") :]: host[k][i] for k in keys}
            infos.append(
                contract_info(
                    raw, elapsed_steps=int(host["elapsed"][i]), position=host["position"][i]
                )
            )
        return infos

    def step(self, actions: NDArray[np.float32], held: NDArray[np.bool_]) -> SubEnvStep:
        import torch

        if held.all():
            # Every sub-env starts over (always so with one): nothing to simulate.
            return _held_step(self.num_envs, self.single_observation_space.shape)
        # The simulator steps all its sub-envs together: held ones take one step from their
        # last state before their partial reset.
        act = torch.as_tensor(np.asarray(actions, dtype=np.float32), device=self.device)
        obs, reward, terminated, truncated, raw_info = self._vec.step(act)
        extra = {
            "obs": obs,
            "reward": reward if self.reward_mode == "dense" else torch.zeros(self.num_envs),
            "terminated": terminated,
            "truncated": truncated,
            "elapsed": self._base.elapsed_steps,
        }
        host = self._gather(
            raw_info, {k: torch.as_tensor(v, device=self.device) for k, v in extra.items()}
        )
        infos = self._infos(host, range(self.num_envs))
        success = np.array([info["success"] for info in infos], dtype=bool)
        if self.reward_mode == "sparse":
            rewards = success.astype(np.float64)
        else:
            rewards = host["reward"].astype(np.float64)
        return SubEnvStep(
            obs=host["obs"].astype(np.float32),
            rewards=rewards,
            terminated=np.asarray(
                success_terminates(
                    host["terminated"].astype(bool) | success,
                    {"fail": host["info/fail"].astype(bool)} if "info/fail" in host else {},
                    terminate_on_success=self.terminate_on_success,
                ),
                dtype=bool,
            ),
            truncated=host["truncated"].astype(bool),
            infos=infos,
        )

    def reset(
        self,
        env_idx: Sequence[int],
        seeds: Sequence[int | None],
        states: Sequence[Mapping[str, Any] | None],
    ) -> tuple[NDArray[np.float32], list[dict[str, Any]]]:
        import torch

        idx = list(env_idx)
        reverse = [idx[j] for j, s in enumerate(states) if s is not None]
        obs, raw_info = self._vec.reset(
            seed=self._seed_list(idx, seeds),
            options={"env_idx": torch.as_tensor(idx, device=self.device)},
        )
        if reverse:
            # Reset with the demo's seed, then restore its state: what the single-env adapter
            # does (ManiSkill's reset_to_env_states skips the task's episode initialisation,
            # and the physics then differs after a restore). set_state_dict applies the states
            # on the GPU as well.
            self._base.set_state_dict(
                _stack_states([s for s in states if s is not None]),
                env_idx=torch.as_tensor(reverse, device=self.device),
            )
            obs, raw_info = self._base.get_obs(), self._base.get_info()
        extra = {"obs": obs, "elapsed": self._base.elapsed_steps}
        host = self._gather(
            raw_info, {k: torch.as_tensor(v, device=self.device) for k, v in extra.items()}
        )
        return host["obs"][idx].astype(np.float32), self._infos(host, idx)

    def _seed_list(self, idx: Sequence[int], seeds: Sequence[int | None]) -> list[int] | None:
        """ManiSkill's per-env seed list for a partial reset (it takes all ``num_envs``): the
        current episode seeds, the reset sub-envs' new ones in their places; ``None`` when every
        reset sub-env leaves its seed to the simulator."""
        if all(s is None for s in seeds):
            return None
        current = getattr(self._base, "_episode_seed", None)
        full = (
            [int(v) for v in np.asarray(current).reshape(-1)]
            if current is not None and np.asarray(current).size == self.num_envs
            else [0] * self.num_envs
        )
        for i, seed in zip(idx, seeds, strict=True):
            if seed is not None:
                full[i] = int(seed)
        return full

    def demo_features(self, seed: int, states: Sequence[Mapping[str, Any]]) -> NDArray[np.float64]:
        """φ(s) of ``states``, restored in sub-env 0 (before training: nothing runs there yet)."""
        rows = []
        for state in states:
            self.reset([0], [seed], [state])
            rows.append(self._gather({}, {})["position"][0])
        return np.stack(rows) if rows else np.zeros((0, 0))

    def close(self) -> None:
        self._vec.close()


class SyncVectorSource:
    """gymnasium's ``SyncVectorEnv`` of CPU ManiSkill envs in SAME_STEP mode, as a batch source.

    SAME_STEP is ``ManiSkillVectorEnv``'s convention: a finished sub-env is reset inside
    ``step``, its last observation and info in ``final_obs`` / ``final_info``. Those are what
    this source reports for it. Each sub-env sits in a :class:`_HeldSubEnv`, which defers that
    same-step reset (the adapter resets the sub-env itself, with the curriculum's start, on the
    next step) and skips the step of a held sub-env, so no sub-env simulates a step the
    per-env path does not.

    Args:
        make_env: Builds one :class:`~bidirpen_ray.envs.maniskill.ManiSkillEnv` (CPU simulator).
        num_envs: Sub-envs.
    """

    def __init__(self, make_env: Callable[[], ManiSkillEnv], num_envs: int) -> None:
        from gymnasium.vector import SyncVectorEnv
        from gymnasium.wrappers.vector import DictInfoToList

        self._held = [_HeldSubEnv(make_env()) for _ in range(num_envs)]
        self._sync = SyncVectorEnv(
            [_returns(env) for env in self._held], autoreset_mode=AutoresetMode.SAME_STEP
        )
        self._list_infos = DictInfoToList(self._sync)
        first: ManiSkillEnv = self._held[0].env  # type: ignore[assignment]
        self.num_envs = int(num_envs)
        self.task_id = first.task_id
        self.control_mode = first.control_mode
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space

    def step(self, actions: NDArray[np.float32], held: NDArray[np.bool_]) -> SubEnvStep:
        for sub, hold in zip(self._held, held, strict=True):
            sub.held = bool(hold)
        result: tuple[Any, Any, Any, Any, list[dict[str, Any]]] = self._list_infos.step(actions)
        raw_obs, rewards, terminated, truncated, infos = result
        obs = np.array(raw_obs, dtype=np.float32)
        out_infos = []
        for i, info in enumerate(infos):
            if terminated[i] or truncated[i]:
                obs[i] = info["final_obs"]
                out_infos.append(dict(info["final_info"]))
            else:
                out_infos.append(dict(info))
        return SubEnvStep(
            obs=obs,
            rewards=np.asarray(rewards, dtype=np.float64),
            terminated=np.asarray(terminated, dtype=bool),
            truncated=np.asarray(truncated, dtype=bool),
            infos=out_infos,
        )

    def reset(
        self,
        env_idx: Sequence[int],
        seeds: Sequence[int | None],
        states: Sequence[Mapping[str, Any] | None],
    ) -> tuple[NDArray[np.float32], list[dict[str, Any]]]:
        obs, infos = [], []
        for i, seed, state in zip(env_idx, seeds, states, strict=True):
            options = None if state is None else {DEMO_STATE_OPTION: state}
            o, info = self._held[i].reset(seed=seed, options=options)
            obs.append(o)
            infos.append(info)
        return np.stack(obs).astype(np.float32), infos

    def demo_features(self, seed: int, states: Sequence[Mapping[str, Any]]) -> NDArray[np.float64]:
        first: ManiSkillEnv = self._held[0].env  # type: ignore[assignment]
        return first.demo_features(seed, states)

    def close(self) -> None:
        self._sync.close()


class _HeldSubEnv(gym.Wrapper[Any, Any, Any, Any]):
    """One sub-env of :class:`SyncVectorSource`: a held sub-env is not stepped, and
    ``SyncVectorEnv``'s same-step reset of a finished one is deferred to the adapter's reset."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        self.held = False
        self._finished = False
        self._last: tuple[Any, dict[str, Any]] = (None, {})

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self.held:
            obs, info = self._last
            return obs, 0.0, False, False, info
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._last = (obs, info)
        self._finished = bool(terminated or truncated)
        return obs, float(reward), bool(terminated), bool(truncated), info

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if self._finished and seed is None and options is None:
            # SyncVectorEnv's SAME_STEP autoreset, right after the final step: deferred.
            self._finished = False
            return self._last
        obs, info = self.env.reset(seed=seed, options=options)
        self._last = (obs, info)
        self._finished = False
        return obs, info


def _returns(env: gym.Env[Any, Any]) -> Callable[[], gym.Env[Any, Any]]:
    """SyncVectorEnv's env factory for an env built already."""
    return lambda: env


def _held_step(num_envs: int, obs_shape: tuple[int, ...] | None) -> SubEnvStep:
    """A step in which every sub-env is held: rows the adapter ignores."""
    return SubEnvStep(
        obs=np.zeros((num_envs, *(obs_shape or ())), dtype=np.float32),
        rewards=np.zeros(num_envs),
        terminated=np.zeros(num_envs, dtype=bool),
        truncated=np.zeros(num_envs, dtype=bool),
        infos=[{} for _ in range(num_envs)],
    )


def _float32_box(space: Any) -> spaces.Box:
    if not isinstance(space, spaces.Box):
        raise ValueError(f"expected a Box space, got {space}")
    return spaces.Box(
        low=np.asarray(space.low, dtype=np.float32),
        high=np.asarray(space.high, dtype=np.float32),
        shape=space.shape,
        dtype=np.float32,
    )


def check_batched_layout(sim_backend: str, num_envs: int) -> None:
    """Refuse what ManiSkill would, from the config alone: several sub-envs on the CPU
    simulator (it runs one env per process), with the setting that works.

    Raises:
        ValueError: naming ``env.sim_backend: gpu`` and RLlib's ``num_envs_per_env_runner``.
    """
    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    if sim_backend == "cpu" and int(num_envs) > 1:
        raise ValueError(
            f"{num_envs} parallel ManiSkill envs in one simulator need the GPU backend "
            "(env.sim_backend: gpu); ManiSkill's CPU simulator runs one env per process: use "
            "env.vectorize: per_env, where RLlib's num_envs_per_env_runner "
            "(env.num_envs_per_env_runner) builds one CPU env each"
        )


def require_cuda(what: str) -> None:
    """Refuse the GPU simulator (or a GPU learner) where torch sees no CUDA device. Checked where
    the run starts, not in the config: a config for a cluster's GPU nodes may be written and
    validated on a laptop.

    Raises:
        ValueError: saying what needs CUDA and the CPU setting that works.
    """
    if not _cuda_available():
        raise ValueError(
            f"{what} needs CUDA (torch.cuda.is_available() is False here); on this machine use "
            "env.sim_backend: cpu with env.vectorize: per_env, and "
            "algorithm.num_gpus_per_learner: 0"
        )


__all__ = [
    "BatchSource",
    "ManiSkillBatchSource",
    "SubEnvStep",
    "SyncVectorSource",
    "check_batched_layout",
    "require_cuda",
]
