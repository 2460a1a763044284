"""The batched ManiSkill env RLlib samples from: N sub-envs, one NEXT_STEP vector env (§V).

RLlib 2.60's EnvRunner expects gymnasium's NEXT_STEP autoreset (a finished sub-env returns its
reset observation on the *next* ``step``, that step's action ignored), while ManiSkill's
``ManiSkillVectorEnv`` resets SAME_STEP (the reset observation at once, the last one in
``final_observation``). :class:`BatchedManiSkillEnv` is the NEXT_STEP view, reached through
RLlib's vector entry point (``gym_env_vectorize_mode: vector_entry_point``; ``env.vectorize:
batched``) over a :class:`~bidirpen_ray.envs.batched.BatchSource`:

* it steps every sub-env at once and resets the ones that finished on the previous step with
  one **partial reset**, so RLlib's episodes are split exactly where ManiSkill's are;
* each sub-env has its own curriculum start stream
  (:class:`~bidirpen_ray.curriculum.starts.EpisodeStarts`, the code the single-env
  :class:`~bidirpen_ray.curriculum.reset_wrapper.CurriculumResetWrapper` runs): reverse starts
  restore demo states in the selected sub-envs only, forward starts take PLR seeds (§III.C);
* each sub-env has its own running penalty
  (:class:`~bidirpen_ray.envs.penalty_wrapper.EpisodePenalty`, the single-env wrapper's code),
  so a batched run shapes rewards exactly as a per-env one (§III.B, §VI.D).

Sub-env i is reset with seed ``seed + i``, as gymnasium's vector envs do, so with the same seeds
and actions a batched run records the episodes a per-env run records
(``tests/integration/test_batched_env.py``). The per-sub-env curriculum and penalty run in
Python, one small call per sub-env and step, as RLlib's own episode bookkeeping does.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from bidirpen_ray.curriculum.starts import EpisodeStarts, reference_set
from bidirpen_ray.demos.maniskill_format import load_demos
from bidirpen_ray.envs.batched import BatchSource, ManiSkillBatchSource
from bidirpen_ray.envs.penalty_wrapper import EpisodePenalty
from bidirpen_ray.specs import CurriculumSpec, PenaltySpec

logger = logging.getLogger(__name__)

#: The curriculum methods the driver's callback calls through ``VectorEnv.call``.
CURRICULUM_CALLS = frozenset(
    {"curriculum_state", "load_curriculum_state", "pop_curriculum_outcomes"}
)


class BatchedManiSkillEnv(VectorEnv[Any, Any, Any]):
    """N ManiSkill sub-envs as one NEXT_STEP gymnasium vector env for RLlib's EnvRunner.

    Args:
        source: The simulated sub-envs (:class:`ManiSkillBatchSource` or
            :class:`SyncVectorSource`).
        curriculum: The curriculum of the run (reverse / forward starts, references, tags);
            ``None``: ordinary resets (the simulator's seeds after the first reset).
        penalty: The in-env penalty (off-policy algorithms); ``None``: raw rewards.
    """

    def __init__(
        self,
        source: BatchSource,
        *,
        curriculum: CurriculumSpec | None = None,
        penalty: PenaltySpec | None = None,
    ) -> None:
        self.source = source
        self.num_envs = source.num_envs
        self.single_observation_space = source.single_observation_space
        self.single_action_space = source.single_action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._action_shape: tuple[int, ...] = tuple(self.single_action_space.shape)
        self.metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}
        self._starts: list[EpisodeStarts] = []
        if curriculum is not None:
            self._starts = _sub_env_starts(curriculum, source)
        self._penalties: list[EpisodePenalty] = (
            [EpisodePenalty(penalty, discrete=False) for _ in range(self.num_envs)]
            if penalty is not None
            else []
        )
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)

    # -- what the curriculum callback calls (VectorEnv.call) ---------------------------------
    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """``name`` on every sub-env's curriculum (:data:`CURRICULUM_CALLS`), one result each."""
        if name not in CURRICULUM_CALLS:
            raise AttributeError(
                f"BatchedManiSkillEnv.call supports {sorted(CURRICULUM_CALLS)}, not {name!r}"
            )
        return tuple(getattr(starts, name)(*args, **kwargs) for starts in self._starts)

    # -- gymnasium's vector API --------------------------------------------------------------
    def reset(
        self, *, seed: int | Sequence[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset every sub-env; an int ``seed`` gives sub-env i the seed ``seed + i``."""
        super().reset(seed=seed if isinstance(seed, int) else None)
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = [int(s) for s in seed]
        every = list(range(self.num_envs))
        obs, infos = self._reset_sub_envs(every, seeds)
        self._needs_reset[:] = False
        return obs, self._merge(infos)

    def _reset_sub_envs(
        self, env_idx: list[int], seeds: Sequence[int | None]
    ) -> tuple[NDArray[np.float32], list[dict[str, Any]]]:
        if self._starts:
            plans = [self._starts[i].plan(s) for i, s in zip(env_idx, seeds, strict=True)]
            obs, raw = self.source.reset(
                env_idx, [p.seed for p in plans], [p.demo_state for p in plans]
            )
            infos = [self._starts[i].begin(info) for i, info in zip(env_idx, raw, strict=True)]
        else:
            obs, infos = self.source.reset(env_idx, seeds, [None] * len(env_idx))
        for i, info in zip(env_idx, infos, strict=True):
            if self._penalties:
                self._penalties[i].begin(info)
        return obs, infos

    def step(
        self, actions: Any
    ) -> tuple[
        NDArray[np.float32],
        NDArray[np.float64],
        NDArray[np.bool_],
        NDArray[np.bool_],
        dict[str, Any],
    ]:
        actions = np.asarray(actions, dtype=np.float32).reshape(
            (self.num_envs, *self._action_shape)
        )
        batch = self.source.step(actions, self._needs_reset)
        obs, rewards = batch.obs, batch.rewards.copy()
        terminated, truncated = batch.terminated.copy(), batch.truncated.copy()
        infos = batch.infos
        resetting = np.flatnonzero(self._needs_reset).tolist()
        for i in range(self.num_envs):
            if self._needs_reset[i]:
                continue
            reward = float(rewards[i])
            term, trunc = bool(terminated[i]), bool(truncated[i])
            info = infos[i]
            if self._starts:
                trunc, info = self._starts[i].advance(reward, term, trunc, info)
            if self._penalties:
                reward, info = self._penalties[i].step(
                    reward, actions[i], info, ends_episode=term or trunc
                )
            rewards[i], truncated[i], infos[i] = reward, trunc, info
        if resetting:
            # NEXT_STEP: this step's action for them is ignored; they start their next episode.
            reset_obs, reset_infos = self._reset_sub_envs(resetting, [None] * len(resetting))
            obs = obs.copy()
            for j, i in enumerate(resetting):
                obs[i] = reset_obs[j]
                infos[i] = reset_infos[j]
                rewards[i], terminated[i], truncated[i] = 0.0, False, False
        self._needs_reset = terminated | truncated
        return obs, rewards, terminated, truncated, self._merge(infos)

    def _merge(self, infos: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        merged: dict[str, Any] = {}
        for i, info in enumerate(infos):
            merged = self._add_info(merged, dict(info), i)
        return merged

    def close_extras(self, **kwargs: Any) -> None:
        self.source.close()


def _sub_env_starts(spec: CurriculumSpec, source: BatchSource) -> list[EpisodeStarts]:
    """One :class:`EpisodeStarts` per sub-env, sharing the demos and their φ rows."""
    demos = load_demos(spec.demos, env_id=source.task_id, count=spec.num_demos)
    same_controller = all(t.control_mode == source.control_mode for t in demos.trajectories)
    features = [source.demo_features(t.seed, t.states()) for t in demos.trajectories]
    # Batched tasks act in a Box: a*_t is known wherever the demos used the env's controller.
    references = reference_set(demos, features, with_actions=same_controller)
    return [
        EpisodeStarts(spec, demos, references, has_reference_actions=same_controller)
        for _ in range(source.num_envs)
    ]


def make_batched_env(
    env_kwargs: Mapping[str, Any],
    num_envs: int,
    *,
    curriculum: CurriculumSpec | None,
    penalty: PenaltySpec | None,
) -> BatchedManiSkillEnv:
    """The batched env of a trial: one ManiSkill simulator with ``num_envs`` sub-envs."""
    kwargs = dict(env_kwargs)
    sim_backend = kwargs.pop("sim_backend", "cpu")
    task_id = kwargs.pop("task_id")
    source = ManiSkillBatchSource(task_id, num_envs=num_envs, sim_backend=sim_backend, **kwargs)
    logger.info("batched %s: %d sub-envs on the %s simulator", task_id, num_envs, sim_backend)
    return BatchedManiSkillEnv(source, curriculum=curriculum, penalty=penalty)
