"""Reverse curriculum over demonstration states (RFCL, Tao et al. 2024; paper §III.C).

Each demonstration i is a trajectory of states ``s_0, …, s_{T_i}``; ``demo_lengths[i]`` is
**T_i, the index of the final state** (equivalently the number of transitions; the demo holds
``T_i + 1`` states). Valid start indices are ``0 … T_i``.

Per demo the curriculum keeps a start pointer t_i, initialised at the demo's end (t_i = T_i).
An episode starts from demo state ``t_i + k`` with k drawn from ``start_weights``
(:class:`~bidirpen_ray.specs.ReverseCurriculumSpec`; by default ``[.5, .25, .125, .0625, .0625]``
for k = 0…4), clipped to T_i. Only episodes that
start *exactly* at t_i count toward the frontier: once the last m of them all succeeded,
t_i ← max(t_i − δ, 0) and the streak restarts. A demo whose t_i is 0 and whose last m episodes
at 0 succeeded is *solved*; the reverse stage ends when more than ``solved_fraction`` of the
demos are solved. Episodes started near the goal get shorter time limits,
``base_time_limit + (T_i − start) // time_limit_divisor`` (RFCL's ``16 + (T_i − start) // 3``).

The class is a plain state machine without Ray: an RLlib callback records outcomes on the
driver and pushes :meth:`ReverseCurriculum.state_dict` to every EnvRunner, which restores it
with :meth:`ReverseCurriculum.load_state_dict` and calls :meth:`ReverseCurriculum.sample_start`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# Keys of :meth:`ReverseCurriculum.progress` (logged under ``env_runners/`` by the callback).
from bidirpen_ray.metrics import (
    REVERSE_MEAN_RELATIVE_POINTER,
    REVERSE_SOLVED_FRACTION,
    REVERSE_STAGE_DONE,
    REVERSE_START_POINTERS,
)
from bidirpen_ray.specs import ReverseCurriculumSpec

logger = logging.getLogger(__name__)


_STATE_VERSION = 1


@dataclass(frozen=True)
class StartChoice:
    """Where a reverse episode starts.

    Attributes:
        demo_id: Index i of the demonstration.
        start_index: Demo state index the episode resets to, ``min(t_i + k, T_i)``.
        time_limit: Episode step limit, ``base_time_limit + (T_i − start_index) // divisor``.
        offset: ``start_index − t_i`` after clipping (0 means the episode counts toward the
            frontier t_i).
    """

    demo_id: int
    start_index: int
    time_limit: int
    offset: int


@dataclass(frozen=True)
class FrontierUpdate:
    """What :meth:`ReverseCurriculum.record` did with one episode outcome.

    Attributes:
        demo_id: Index i of the demonstration.
        counted: Whether the episode started exactly at t_i (only those count).
        moved: Whether t_i moved back by δ because of this episode.
        start_pointer: t_i after the update.
        solved: Whether demo i is solved after the update.
    """

    demo_id: int
    counted: bool
    moved: bool
    start_pointer: int
    solved: bool


class ReverseCurriculum:
    """RFCL per-demo reverse curriculum (Tao et al. 2024, "Reverse Forward Curriculum Learning").

    Args:
        demo_lengths: T_i per demo, the index of the demo's final state (≥ 1).
        settings: δ (``step_size``), m (``success_streak``), the start offsets' weights, the
            solved share that ends the stage (with 1.0 the stage is done once every demo is
            solved) and the time limit's two parts; validated by the model itself.
        rng_seed: Seed of the internal generator used when ``sample_start`` gets no ``rng``.

    Raises:
        ValueError: ``demo_lengths`` is empty or holds a length below 1.
    """

    def __init__(
        self,
        demo_lengths: Sequence[int],
        settings: ReverseCurriculumSpec,
        *,
        rng_seed: int | None = None,
    ) -> None:
        lengths = [int(t) for t in demo_lengths]
        if not lengths:
            raise ValueError("demo_lengths must hold at least one demo, got an empty sequence")
        if any(t < 1 for t in lengths):
            raise ValueError(f"demo_lengths must all be >= 1 (final state index), got {lengths}")
        weights = np.asarray(settings.start_weights, dtype=np.float64)
        self._lengths: tuple[int, ...] = tuple(lengths)
        self._step_size = settings.step_size
        self._m = settings.success_streak
        # Renormalise away the tolerance so numpy's choice() accepts the weights exactly.
        self._weights = weights / weights.sum()
        self._solved_fraction = settings.solved_fraction
        self._base_time_limit = settings.base_time_limit
        self._divisor = settings.time_limit_divisor
        self._rng = np.random.default_rng(rng_seed)
        # t_i, the consecutive-success count at t_i, and the solved flags; plain lists per
        # instance (RFCL kept shared class-level deques, which leaked between instances).
        self._pointers: list[int] = list(lengths)
        self._streaks: list[int] = [0] * len(lengths)
        self._solved: list[bool] = [False] * len(lengths)

    # -- read-only views ------------------------------------------------------------------
    @property
    def num_demos(self) -> int:
        """Number of demonstrations."""
        return len(self._lengths)

    @property
    def demo_lengths(self) -> tuple[int, ...]:
        """T_i per demo (final state index)."""
        return self._lengths

    @property
    def start_pointers(self) -> tuple[int, ...]:
        """Current frontier t_i per demo."""
        return tuple(self._pointers)

    @property
    def solved(self) -> tuple[bool, ...]:
        """Whether each demo is solved (t_i = 0 and the last m episodes at 0 succeeded)."""
        return tuple(self._solved)

    @property
    def solved_share(self) -> float:
        """Fraction of solved demos."""
        return sum(self._solved) / len(self._solved)

    @property
    def stage_done(self) -> bool:
        """True when the solved share exceeds ``solved_fraction`` (or every demo is solved)."""
        return self.solved_share > self._solved_fraction or all(self._solved)

    # -- curriculum -----------------------------------------------------------------------
    def time_limit(self, demo_id: int, start_index: int) -> int:
        """Step limit ``base_time_limit + (T_i − start_index) // time_limit_divisor``."""
        self._check_demo(demo_id)
        self._check_start(demo_id, start_index)
        return self._base_time_limit + (self._lengths[demo_id] - start_index) // self._divisor

    def sample_start(self, rng: np.random.Generator | None = None) -> StartChoice:
        """Draw a reverse start.

        The demo i is uniform over the unsolved demos (over all demos once every one is
        solved); the start index is ``min(t_i + k, T_i)`` with k ~ ``start_weights``.

        Args:
            rng: Generator to draw from; the internal one (seeded by ``rng_seed``) if None.
        """
        gen = self._rng if rng is None else rng
        candidates = [i for i, done in enumerate(self._solved) if not done]
        if not candidates:
            candidates = list(range(self.num_demos))
        demo_id = candidates[int(gen.integers(len(candidates)))]
        k = int(gen.choice(self._weights.size, p=self._weights))
        t_i = self._pointers[demo_id]
        start = min(t_i + k, self._lengths[demo_id])
        return StartChoice(
            demo_id=demo_id,
            start_index=start,
            time_limit=self.time_limit(demo_id, start),
            offset=start - t_i,
        )

    def record(self, demo_id: int, start_index: int, success: bool) -> FrontierUpdate:
        """Record one reverse episode's outcome.

        Only an episode with ``start_index == t_i`` counts: a success extends the streak at
        t_i, a failure resets it to 0. When the streak reaches m, t_i ← max(t_i − δ, 0) and the
        streak restarts; if t_i was already 0 the demo becomes solved (solved is permanent).

        Raises:
            ValueError: ``demo_id`` or ``start_index`` is out of range.
        """
        self._check_demo(demo_id)
        self._check_start(demo_id, start_index)
        t_i = self._pointers[demo_id]
        if self._solved[demo_id] or start_index != t_i:
            return FrontierUpdate(demo_id, False, False, t_i, self._solved[demo_id])
        self._streaks[demo_id] = self._streaks[demo_id] + 1 if success else 0
        moved = False
        if self._streaks[demo_id] >= self._m:
            self._streaks[demo_id] = 0
            if t_i == 0:
                self._solved[demo_id] = True
                logger.debug("reverse curriculum: demo %d solved", demo_id)
            else:
                self._pointers[demo_id] = max(t_i - self._step_size, 0)
                moved = True
                logger.debug(
                    "reverse curriculum: demo %d t_i %d -> %d",
                    demo_id,
                    t_i,
                    self._pointers[demo_id],
                )
        return FrontierUpdate(demo_id, True, moved, self._pointers[demo_id], self._solved[demo_id])

    def progress(self) -> dict[str, Any]:
        """Metrics: mean t_i / T_i (1 at the start, 0 when all are back at s_0), solved share,
        whether the stage is done and the per-demo pointers t_i."""
        relative = [t / T for t, T in zip(self._pointers, self._lengths, strict=True)]
        return {
            REVERSE_MEAN_RELATIVE_POINTER: float(np.mean(relative)),
            REVERSE_SOLVED_FRACTION: self.solved_share,
            REVERSE_STAGE_DONE: self.stage_done,
            REVERSE_START_POINTERS: list(self._pointers),
        }

    # -- persistence ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Plain JSON-able state: pointers t_i, streaks, solved flags and the internal rng.

        Hyperparameters (δ, m, weights, …) are constructor configuration and are not included;
        ``demo_lengths`` is, so that a mismatching restore is caught.
        """
        return {
            "version": _STATE_VERSION,
            "demo_lengths": list(self._lengths),
            "start_pointers": list(self._pointers),
            "streaks": list(self._streaks),
            "solved": list(self._solved),
            "rng_state": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (e.g. pushed to an EnvRunner by the callback).

        Raises:
            ValueError: The state is of another version, has other demo lengths or holds
                pointers / streaks outside their ranges.
        """
        if state.get("version") != _STATE_VERSION:
            raise ValueError(f"state version must be {_STATE_VERSION}, got {state.get('version')}")
        lengths = [int(t) for t in state["demo_lengths"]]
        if lengths != list(self._lengths):
            raise ValueError(
                f"state demo_lengths {lengths} do not match this curriculum's {list(self._lengths)}"
            )
        pointers = [int(t) for t in state["start_pointers"]]
        streaks = [int(s) for s in state["streaks"]]
        solved = [bool(s) for s in state["solved"]]
        n = len(lengths)
        if len(pointers) != n or len(streaks) != n or len(solved) != n:
            raise ValueError(f"state start_pointers, streaks and solved must each have {n} entries")
        if any(not 0 <= t <= T for t, T in zip(pointers, lengths, strict=True)):
            raise ValueError(f"state start_pointers must lie in [0, T_i], got {pointers}")
        if any(s < 0 or s >= self._m for s in streaks):
            raise ValueError(f"state streaks must lie in [0, m - 1 = {self._m - 1}], got {streaks}")
        self._pointers = pointers
        self._streaks = streaks
        self._solved = solved
        self._rng.bit_generator.state = state["rng_state"]

    # -- checks ---------------------------------------------------------------------------
    def _check_demo(self, demo_id: int) -> None:
        if not 0 <= demo_id < self.num_demos:
            raise ValueError(f"demo_id must be in [0, {self.num_demos - 1}], got {demo_id}")

    def _check_start(self, demo_id: int, start_index: int) -> None:
        T_i = self._lengths[demo_id]
        if not 0 <= start_index <= T_i:
            raise ValueError(f"start_index must be in [0, T_i = {T_i}], got {start_index}")
