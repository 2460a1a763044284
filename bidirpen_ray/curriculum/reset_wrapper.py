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
from dataclasses import asdict, dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from bidirpen_ray import info_keys
from bidirpen_ray.curriculum.forward import ForwardCurriculum
from bidirpen_ray.curriculum.reverse import ReverseCurriculum
from bidirpen_ray.demos.maniskill_format import DemoDataset, load_demos
from bidirpen_ray.envs.demo_state_env import DEMO_STATE_OPTION, DemoStateEnv
from bidirpen_ray.reference import ReferenceSet, ReferenceTrajectory
from bidirpen_ray.specs import CurriculumSpec

#: ``CurriculumSpec.schedule`` of RFCL's two stages (reverse only, then forward only).
STAGED = "staged"

logger = logging.getLogger(__name__)

FORWARD = "forward"
REVERSE = "reverse"


@dataclass(frozen=True)
class EpisodeOutcome:
    """One finished curriculum episode, as the callback records it."""

    direction: str
    demo_id: int
    start_index: int
    seed: int
    success: bool
    episode_return: float


def build_curricula(
    spec: CurriculumSpec, demo_lengths: tuple[int, ...]
) -> tuple[ReverseCurriculum, ForwardCurriculum]:
    """The two state machines of ``spec`` over demos of lengths ``demo_lengths`` (T_i)."""
    rev = spec.reverse
    fwd = spec.forward
    reverse = ReverseCurriculum(
        demo_lengths,
        step_size=rev.step_size,
        success_streak=rev.success_streak,
        start_weights=rev.start_weights,
        solved_fraction=rev.solved_fraction,
        base_time_limit=rev.base_time_limit,
        time_limit_divisor=rev.time_limit_divisor,
        rng_seed=spec.seed,
    )
    forward = ForwardCurriculum(
        range(fwd.first_seed, fwd.first_seed + fwd.num_seeds),
        temperature=fwd.temperature,
        staleness_coef=fwd.staleness_coef,
        score_window=fwd.score_window,
        rng_seed=spec.seed,
    )
    return reverse, forward


def demo_features(env: DemoStateEnv, demos: DemoDataset) -> list[np.ndarray]:
    """φ(s*_k) for every state of every demo, ``[T_i + 1, F]`` each (the env restores them)."""
    return [env.demo_features(traj.seed, traj.states()) for traj in demos.trajectories]


class CurriculumResetWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """Reverse / forward curriculum resets (RFCL, Tao et al. 2024) on a grid maze or ManiSkill task.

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
        self._base: DemoStateEnv = base
        tick = time.perf_counter()
        self.demos = load_demos(spec.demos, env_id=base.task_id)
        continuous = isinstance(env.action_space, gym.spaces.Box)
        same_controller = all(t.control_mode == base.control_mode for t in self.demos.trajectories)
        # a*_t is for the continuous off-reference term (§VI.D); discrete sets report A*_t.
        self.has_reference_actions = continuous and same_controller
        self.references = ReferenceSet.from_features(
            demo_features(base, self.demos),
            [t.seed for t in self.demos.trajectories],
            [t.actions if self.has_reference_actions else None for t in self.demos.trajectories],
        )
        logger.debug(
            "curriculum wrapper: %d demos of %s in %.2fs",
            len(self.references),
            base.task_id,
            time.perf_counter() - tick,
        )
        self.bidirectional = spec.bidirectional
        self.staged = spec.bidirectional and spec.schedule == STAGED
        # q_c = λ q_F + (1 − λ) q_R (§III.C): a share 1 − λ of the resets start in reverse.
        self.reverse_probability = 1.0 - spec.forward_fraction if spec.bidirectional else 0.0
        self.reverse, self.forward = build_curricula(spec, self.references.demo_lengths)
        self._rng = np.random.default_rng(spec.seed)
        self._outcomes: list[EpisodeOutcome] = []
        self._tags: dict[str, Any] = {}
        self._reference = ReferenceTrajectory(np.zeros((1, 1)))
        self._reference_tuple: tuple[tuple[float, ...], ...] | None = None
        self._time_limit: int | None = None
        self._steps = 0
        self._return = 0.0

    # -- curriculum state (called through VectorEnv.call by the RLlib callback) -------------
    def curriculum_state(self) -> dict[str, Any]:
        return {"reverse": self.reverse.state_dict(), "forward": self.forward.state_dict()}

    def load_curriculum_state(self, state: Mapping[str, Any]) -> None:
        """Adopt the driver's curricula (pointers t_i, PLR windows); the local rng is kept."""
        for machine, key in ((self.reverse, REVERSE), (self.forward, FORWARD)):
            if key in state:
                own_rng = machine.state_dict()["rng_state"]
                machine.load_state_dict({**state[key], "rng_state": own_rng})

    def pop_curriculum_outcomes(self) -> list[dict[str, Any]]:
        """Outcomes of the episodes finished since the last call (then forgotten here)."""
        out = [asdict(o) for o in self._outcomes]
        self._outcomes = []
        return out

    def _starts_in_reverse(self) -> bool:
        """λ (``mixed``), or RFCL's stages (``staged``): reverse until the driver's reverse
        curriculum -- loaded into this wrapper after every iteration -- reports its stage done,
        forward from then on. One draw of the rng either way, so the stream of starts is the
        same function of the seed."""
        draw = self._rng.random()
        if self.staged:
            return not self.reverse.stage_done
        return bool(draw < self.reverse_probability)

    # -- gym API ----------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._steps = 0
        self._return = 0.0
        if self._starts_in_reverse():
            choice = self.reverse.sample_start(self._rng)
            traj = self.demos.trajectories[choice.demo_id]
            # Through the whole wrapper chain (gymnasium's order checker sees the reset).
            obs, info = self.env.reset(
                seed=traj.seed,
                options={DEMO_STATE_OPTION: traj.env_state(choice.start_index)},
            )
            self._reference = self.references.reverse(choice.demo_id, choice.start_index)
            self._reference_tuple = tuple(map(tuple, self._reference.states.tolist()))
            self._time_limit = choice.time_limit
            self._tags = {
                info_keys.IS_REVERSE: True,
                info_keys.DEMO_ID: choice.demo_id,
                info_keys.START_INDEX: choice.start_index,
                info_keys.RESET_SEED: traj.seed,
            }
        else:
            if self.bidirectional:
                episode_seed = self.forward.sample_seed(self._rng)
            else:
                episode_seed = int(self._rng.integers(2**31 - 1))
            obs, info = self.env.reset(seed=episode_seed, options=options)
            self._reference = self.references.forward(episode_seed, info[info_keys.POSITION])
            # An env that plans its own exact reference (the grid's BFS from this start) keeps it.
            self._reference_tuple = (
                None
                if info_keys.REFERENCE in info
                else tuple(map(tuple, self._reference.states.tolist()))
            )
            self._time_limit = None
            self._tags = {
                info_keys.IS_REVERSE: False,
                info_keys.DEMO_ID: int(self._reference.demo_id or 0),
                info_keys.START_INDEX: 0,
                info_keys.RESET_SEED: episode_seed,
            }
        return obs, self._tag(info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        self._return += float(reward)
        if self._time_limit is not None and self._steps >= self._time_limit:
            truncated = True
        if terminated or truncated:
            self._outcomes.append(
                EpisodeOutcome(
                    direction=REVERSE if self._tags[info_keys.IS_REVERSE] else FORWARD,
                    demo_id=int(self._tags[info_keys.DEMO_ID]),
                    start_index=int(self._tags[info_keys.START_INDEX]),
                    seed=int(self._tags[info_keys.RESET_SEED]),
                    success=bool(info.get(info_keys.SUCCESS, False)),
                    episode_return=self._return,
                )
            )
        return obs, reward, terminated, truncated, self._tag(info)

    def _tag(self, info: dict[str, Any]) -> dict[str, Any]:
        info = dict(info)
        info.update(self._tags)
        if self._reference_tuple is not None:
            info[info_keys.REFERENCE] = self._reference_tuple
        if self.has_reference_actions:
            # a*_t from the whole demo, so a reverse start at its final state (an empty
            # suffix) still has one: past the demo's end its last action is repeated.
            demo = self.references[int(self._tags[info_keys.DEMO_ID])]
            info[info_keys.REFERENCE_ACTION] = demo.aligned_actions(
                self._reference.start_index + self._steps
            )
        return info
