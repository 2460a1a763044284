"""The gymnasium wrapper that performs the bidirectional curriculum's resets (§III.C, Fig. 6).

:class:`CurriculumResetWrapper` wraps any env implementing
:class:`~bidirpen_ray.envs.demo_state_env.DemoStateEnv` (the grid maze and ManiSkill tasks) and
the experiment's demonstrations (one :class:`~bidirpen_ray.demos.maniskill_format.DemoDataset`).
Every reset picks a direction, and this is the one place where λ
(``curriculum.forward_fraction``) is applied: with probability 1 − λ a **reverse** start (the
:class:`~bidirpen_ray.curriculum.reverse.ReverseCurriculum` picks demo i and state index k; the
env is reset with the demo's seed and started in its state k; the episode gets RFCL's shorter
time limit), else a **forward** start from the task's ordinary initial distribution (with
``bidirectional`` on, the seed comes from the
:class:`~bidirpen_ray.curriculum.forward.ForwardCurriculum`; off, from a plain seeded generator).

Every info of the episode carries its tags (:mod:`bidirpen_ray.info_keys`): ``is_reverse``,
``demo_id``, ``start_index``, ``reset_seed``, and the reference τ* (``reference``): the demo
suffix from k for reverse episodes; for forward ones the env's own reference where it reports one
(the grid's BFS path from the actual start), else the seed's demo or the nearest by φ(s_0). Where
the demos' controller is the env's and actions are continuous, ``reference_action`` a*_t too
(§VI.D). Finished episodes' outcomes queue up until the driver's
:class:`~bidirpen_ray.curriculum.callback.CurriculumCallback` collects them
(:meth:`pop_curriculum_outcomes`) and pushes the advanced state back
(:meth:`load_curriculum_state`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from bidirpen_ray.curriculum.starts import (
    FORWARD,
    REVERSE,
    STAGED,
    EpisodeOutcome,
    EpisodeStarts,
    build_curricula,
    reference_set,
)
from bidirpen_ray.demos.maniskill_format import DemoDataset, load_demos
from bidirpen_ray.envs.demo_state_env import DEMO_STATE_OPTION, DemoStateEnv
from bidirpen_ray.specs import CurriculumSpec

__all__ = [
    "FORWARD",
    "REVERSE",
    "STAGED",
    "CurriculumResetWrapper",
    "EpisodeOutcome",
    "build_curricula",
    "demo_features",
    "starts_for_env",
]

logger = logging.getLogger(__name__)


def demo_features(env: DemoStateEnv, demos: DemoDataset) -> list[np.ndarray]:
    """φ(s*_k) for every state of every demo, ``[T_i + 1, F]`` each (the env restores them)."""
    return [env.demo_features(traj.seed, traj.states()) for traj in demos.trajectories]


def starts_for_env(spec: CurriculumSpec, base: DemoStateEnv, *, continuous: bool) -> EpisodeStarts:
    """The :class:`EpisodeStarts` of ``spec`` for ``base``: its demos loaded (checked against
    the task) and their φ rows computed by restoring every demo state in ``base``."""
    tick = time.perf_counter()
    demos = load_demos(spec.demos, env_id=base.task_id, count=spec.num_demos)
    same_controller = all(t.control_mode == base.control_mode for t in demos.trajectories)
    # a*_t is for the continuous off-reference term (§VI.D); discrete sets report A*_t.
    with_actions = continuous and same_controller
    references = reference_set(demos, demo_features(base, demos), with_actions=with_actions)
    logger.debug(
        "curriculum: %d demos of %s in %.2fs",
        len(references),
        base.task_id,
        time.perf_counter() - tick,
    )
    return EpisodeStarts(spec, demos, references, has_reference_actions=with_actions)


class CurriculumResetWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """Reverse / forward curriculum resets (RFCL, Tao et al. 2024) on a grid maze or ManiSkill task.

    The starts, tags and outcomes are :class:`~bidirpen_ray.curriculum.starts.EpisodeStarts`'
    (``self.starts``); this wrapper performs them through the wrapped env.

    Args:
        env: An env whose ``unwrapped`` is a
            :class:`~bidirpen_ray.envs.demo_state_env.DemoStateEnv` (possibly wrapped by
            gymnasium's checkers).
        spec: The experiment's :class:`~bidirpen_ray.specs.CurriculumSpec` (demo file, λ, both
            curricula, seed), built once from the schema.

    Raises:
        ValueError: The env cannot reset to demo states, or the demos are of another task or
            lack env states.
    """

    def __init__(self, env: gym.Env[Any, Any], spec: CurriculumSpec) -> None:
        super().__init__(env)
        base: Any = env.unwrapped
        if not isinstance(base, DemoStateEnv):
            raise ValueError(
                f"CurriculumResetWrapper needs an env with task_id, control_mode, reset_to_state "
                f"and demo_features (DemoStateEnv), got {type(base).__name__}"
            )
        continuous = isinstance(env.action_space, gym.spaces.Box)
        self.starts = starts_for_env(spec, base, continuous=continuous)

    # Read by tests and benchmarks; the state machines live in ``self.starts``.
    @property
    def demos(self) -> DemoDataset:
        return self.starts.demos

    @property
    def references(self) -> Any:
        return self.starts.references

    @property
    def reverse(self) -> Any:
        return self.starts.reverse

    @property
    def forward(self) -> Any:
        return self.starts.forward

    @property
    def has_reference_actions(self) -> bool:
        return self.starts.has_reference_actions

    @property
    def reverse_probability(self) -> float:
        return self.starts.reverse_probability

    # -- curriculum state (called through VectorEnv.call by the RLlib callback) -------------
    def curriculum_state(self) -> dict[str, Any]:
        return self.starts.curriculum_state()

    def load_curriculum_state(self, state: Mapping[str, Any]) -> None:
        """Adopt the driver's curricula (pointers t_i, PLR windows); the local rng is kept."""
        self.starts.load_curriculum_state(state)

    def pop_curriculum_outcomes(self) -> list[dict[str, Any]]:
        """Outcomes of the episodes finished since the last call (then forgotten here)."""
        return self.starts.pop_curriculum_outcomes()

    # -- gym API ----------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        start = self.starts.plan(seed)
        if start.demo_state is not None:
            # Through the whole wrapper chain (gymnasium's order checker sees the reset).
            obs, info = self.env.reset(
                seed=start.seed, options={DEMO_STATE_OPTION: start.demo_state}
            )
        else:
            obs, info = self.env.reset(seed=start.seed, options=options)
        return obs, self.starts.begin(info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        truncated, tagged = self.starts.advance(float(reward), terminated, truncated, info)
        return obs, reward, terminated, truncated, tagged
