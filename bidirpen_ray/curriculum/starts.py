"""One env's episode starts under the bidirectional curriculum (§III.C, Fig. 6), env-free.

:class:`EpisodeStarts` is the curriculum's per-env state machine, separated from any env so the
same code serves one gymnasium env (:class:`~bidirpen_ray.curriculum.reset_wrapper.
CurriculumResetWrapper`) and every sub-env of a batched simulator
(:class:`~bidirpen_ray.envs.batched.BatchedManiSkillEnv`, one instance per sub-env, resets issued
as partial resets). Each episode goes through three calls:

1. :meth:`EpisodeStarts.plan` draws the start: with probability 1 − λ
   (``curriculum.forward_fraction``) a **reverse** start -- demo i, state index k from the
   :class:`~bidirpen_ray.curriculum.reverse.ReverseCurriculum`, reset seed and env state to
   restore, RFCL's shorter time limit -- else a **forward** start from the task's ordinary
   initial distribution, its seed from the
   :class:`~bidirpen_ray.curriculum.forward.ForwardCurriculum` (bidirectional on) or a plain
   seeded generator (off);
2. :meth:`EpisodeStarts.begin` tags the reset info once the env has made that start: the
   reference τ* (the demo suffix from k, or the forward seed's demo / the nearest by φ(s_0)),
   ``is_reverse``, ``demo_id``, ``start_index``, ``reset_seed`` and, for continuous actions
   with the demos' controller, a*_t (§VI.D);
3. :meth:`EpisodeStarts.advance` tags each step's info, applies the reverse time limit and
   queues the finished episode's :class:`EpisodeOutcome` for the driver's
   :class:`~bidirpen_ray.curriculum.callback.CurriculumCallback`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from bidirpen_ray import info_keys
from bidirpen_ray.curriculum.forward import ForwardCurriculum
from bidirpen_ray.curriculum.reverse import ReverseCurriculum
from bidirpen_ray.demos.maniskill_format import DemoDataset
from bidirpen_ray.reference import ReferenceSet, ReferenceTrajectory
from bidirpen_ray.specs import CurriculumSpec

#: ``CurriculumSpec.schedule`` of RFCL's two stages (reverse only, then forward only).
STAGED = "staged"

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


@dataclass(frozen=True)
class PlannedStart:
    """Where the next episode starts: reset with ``seed``, then restore ``demo_state`` if set."""

    seed: int
    demo_state: Mapping[str, Any] | None

    @property
    def is_reverse(self) -> bool:
        return self.demo_state is not None


def build_curricula(
    spec: CurriculumSpec, demo_lengths: tuple[int, ...]
) -> tuple[ReverseCurriculum, ForwardCurriculum]:
    """The two state machines of ``spec`` over demos of lengths ``demo_lengths`` (T_i)."""
    fwd = spec.forward
    reverse = ReverseCurriculum(demo_lengths, spec.reverse, rng_seed=spec.seed)
    forward = ForwardCurriculum(
        range(fwd.first_seed, fwd.first_seed + fwd.num_seeds), fwd, rng_seed=spec.seed
    )
    return reverse, forward


class EpisodeStarts:
    """The curriculum's starts, tags and outcomes for one env (or one sub-env of a batch).

    Args:
        spec: The experiment's :class:`~bidirpen_ray.specs.CurriculumSpec`.
        demos: The demo dataset ``spec.demos`` names (loaded once, shared between sub-envs).
        references: φ of every demo state as a :class:`~bidirpen_ray.reference.ReferenceSet`
            (shared too: it is read-only).
        has_reference_actions: Whether infos carry a*_t (continuous actions, demos recorded
            with the env's controller; §VI.D).
    """

    def __init__(
        self,
        spec: CurriculumSpec,
        demos: DemoDataset,
        references: ReferenceSet,
        *,
        has_reference_actions: bool,
    ) -> None:
        self.demos = demos
        self.references = references
        self.has_reference_actions = has_reference_actions
        self.bidirectional = spec.bidirectional
        self.staged = spec.bidirectional and spec.schedule == STAGED
        # q_c = λ q_F + (1 − λ) q_R (§III.C): a share 1 − λ of the resets start in reverse.
        self.reverse_probability = 1.0 - spec.forward_fraction if spec.bidirectional else 0.0
        self.reverse, self.forward = build_curricula(spec, references.demo_lengths)
        self._rng = np.random.default_rng(spec.seed)
        self._outcomes: list[EpisodeOutcome] = []
        self._tags: dict[str, Any] = {}
        self._pending: dict[str, Any] = {}
        self._reference = ReferenceTrajectory(np.zeros((1, 1)))
        self._reference_tuple: tuple[tuple[float, ...], ...] | None = None
        self._time_limit: int | None = None
        self._steps = 0
        self._return = 0.0

    # -- curriculum state (the RLlib callback reaches it through VectorEnv.call) ------------
    def curriculum_state(self) -> dict[str, Any]:
        return {REVERSE: self.reverse.state_dict(), FORWARD: self.forward.state_dict()}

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

    # -- one episode -----------------------------------------------------------------------
    def _starts_in_reverse(self) -> bool:
        """λ (``mixed``), or RFCL's stages (``staged``): reverse until the driver's reverse
        curriculum -- loaded here after every iteration -- reports its stage done, forward from
        then on. One draw of the rng either way, so the stream of starts is the same function
        of the seed."""
        draw = self._rng.random()
        if self.staged:
            return not self.reverse.stage_done
        return bool(draw < self.reverse_probability)

    def plan(self, seed: int | None = None) -> PlannedStart:
        """Draw the next episode's start; ``seed`` re-seeds this env's start stream first."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._steps = 0
        self._return = 0.0
        if self._starts_in_reverse():
            choice = self.reverse.sample_start(self._rng)
            traj = self.demos.trajectories[choice.demo_id]
            self._reference = self.references.reverse(choice.demo_id, choice.start_index)
            self._reference_tuple = tuple(map(tuple, self._reference.states.tolist()))
            self._time_limit = choice.time_limit
            self._pending = {
                info_keys.IS_REVERSE: True,
                info_keys.DEMO_ID: choice.demo_id,
                info_keys.START_INDEX: choice.start_index,
                info_keys.RESET_SEED: traj.seed,
            }
            return PlannedStart(traj.seed, traj.env_state(choice.start_index))
        if self.bidirectional:
            episode_seed = self.forward.sample_seed(self._rng)
        else:
            episode_seed = int(self._rng.integers(2**31 - 1))
        self._time_limit = None
        self._pending = {info_keys.IS_REVERSE: False, info_keys.RESET_SEED: episode_seed}
        return PlannedStart(episode_seed, None)

    def begin(self, info: Mapping[str, Any]) -> dict[str, Any]:
        """The reset info of the start :meth:`plan` drew, tagged (its reference included)."""
        tags = dict(self._pending)
        if not tags[info_keys.IS_REVERSE]:
            seed = int(tags[info_keys.RESET_SEED])
            self._reference = self.references.forward(seed, info[info_keys.POSITION])
            # An env that plans its own exact reference (the grid's BFS from this start) keeps it.
            self._reference_tuple = (
                None
                if info_keys.REFERENCE in info
                else tuple(map(tuple, self._reference.states.tolist()))
            )
            tags[info_keys.DEMO_ID] = int(self._reference.demo_id or 0)
            tags[info_keys.START_INDEX] = 0
        self._tags = tags
        return self._tag(info)

    def advance(
        self,
        reward: float,
        terminated: bool,
        truncated: bool,
        info: Mapping[str, Any],
    ) -> tuple[bool, dict[str, Any]]:
        """One step of the episode: ``(truncated, tagged info)``, with the reverse time limit
        applied and the outcome queued when the episode ends."""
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
        return truncated, self._tag(info)

    def _tag(self, info: Mapping[str, Any]) -> dict[str, Any]:
        tagged = dict(info)
        tagged.update(self._tags)
        if self._reference_tuple is not None:
            tagged[info_keys.REFERENCE] = self._reference_tuple
        if self.has_reference_actions:
            # a*_t from the whole demo, so a reverse start at its final state (an empty
            # suffix) still has one: past the demo's end its last action is repeated.
            demo = self.references[int(self._tags[info_keys.DEMO_ID])]
            tagged[info_keys.REFERENCE_ACTION] = demo.aligned_actions(
                self._reference.start_index + self._steps
            )
        return tagged


def reference_set(
    demos: DemoDataset, features: Sequence[np.ndarray], *, with_actions: bool
) -> ReferenceSet:
    """The demos' :class:`ReferenceSet` from φ of their states (``[T_i + 1, F]`` each)."""
    return ReferenceSet.from_features(
        list(features),
        [t.seed for t in demos.trajectories],
        [t.actions if with_actions else None for t in demos.trajectories],
    )
