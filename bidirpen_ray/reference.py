"""Reference trajectories τ*: forward per seed, reverse as demo suffixes, and their look-ups.

The references of the penalty (§III.B–C; docs/method.md "Reference trajectories"):

* a **forward** episode's reference τ*_F is the demo recorded from the same reset seed, else the
  demo whose initial state is nearest (by the deviation features φ(s_0));
* a **reverse** episode started from demo state k has τ*_R = the demo's suffix from k;
* alignment: s*_t = τ*[min(t, T*)] (time-aligned) or, with ``align: nearest``, the reference
  state closest to s_t within ±w steps of t.

A :class:`ReferenceTrajectory` holds τ* as deviation features ``[T* + 1, F]`` plus, where known,
the reference actions a*_t ``[T*, A]`` (continuous unused-action term, §VI.D). The demo dataset
of either task family (:meth:`ReferenceSet.from_features`, φ of every demo state) gives reverse
episodes their suffixes and ManiSkill's forward episodes theirs; the grid maze plans the exact BFS
path from a forward episode's actual start itself (:func:`grid_reference`), behind the same type.
Look-ups are batched numpy and Ray-free.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ReferenceTrajectory:
    """τ* as features.

    Attributes:
        states: φ(s*_0 … s*_T*), ``float64[T* + 1, F]``.
        actions: a*_0 … a*_{T*−1}, ``[T*, A]``, or None where no actions are known.
        seed: Reset seed of the demo this comes from (None for synthetic references).
        demo_id: Index of the demo in its :class:`ReferenceSet` (None outside a set).
        start_index: Demo index of ``states[0]`` (0 for a whole demo, k for a reverse suffix).
    """

    states: FloatArray
    actions: NDArray[Any] | None = None
    seed: int | None = None
    demo_id: int | None = None
    start_index: int = 0

    def __post_init__(self) -> None:
        states = np.asarray(self.states, dtype=np.float64)
        if states.ndim != 2 or states.shape[0] < 1:
            raise ValueError(
                f"reference states must be [T* + 1, F] with T* >= 0, got {states.shape}"
            )
        object.__setattr__(self, "states", states)
        if self.actions is not None:
            actions = np.asarray(self.actions)
            if actions.shape[0] != states.shape[0] - 1:
                raise ValueError(
                    f"reference actions must have T* = {states.shape[0] - 1} rows, "
                    f"got {actions.shape[0]}"
                )
            object.__setattr__(self, "actions", actions)

    @property
    def length(self) -> int:
        """T*, the final state index."""
        return int(self.states.shape[0] - 1)

    def suffix(self, k: int) -> ReferenceTrajectory:
        """τ*_R from demo index k: ``states[k:]``, ``actions[k:]`` (§III.C reverse reference)."""
        if not 0 <= k <= self.length:
            raise ValueError(f"suffix start must be in [0, T* = {self.length}], got {k}")
        return ReferenceTrajectory(
            states=self.states[k:],
            actions=None if self.actions is None else self.actions[k:],
            seed=self.seed,
            demo_id=self.demo_id,
            start_index=self.start_index + k,
        )

    def aligned_states(self, t: ArrayLike) -> FloatArray:
        """s*_t = τ*[min(t, T*)], batched over t (any shape; result ``[..., F]``)."""
        return time_aligned(self.states, t)

    def aligned_actions(self, t: ArrayLike) -> NDArray[Any]:
        """a*_t = actions[min(t, T* − 1)]; past the demo's end its last action is repeated.

        Raises:
            ValueError: The reference has no actions, or T* = 0.
        """
        if self.actions is None or self.length == 0:
            raise ValueError("this reference has no actions (a*_t is unknown)")
        idx = np.minimum(np.asarray(t, dtype=np.int64), self.length - 1)
        if np.any(idx < 0):
            raise ValueError("step indices must be >= 0")
        return self.actions[idx]

    def nearest_states(self, states: ArrayLike, t: ArrayLike, window: int) -> FloatArray:
        """Per query, the reference state closest to ``states[i]`` among τ*[t_i − w … t_i + w]."""
        return nearest_in_window(self.states, states, t, window)


def time_aligned(reference: ArrayLike, t: ArrayLike) -> FloatArray:
    """``reference[min(t, T*)]`` for every index in ``t`` (time-aligned s*_t; docs/method.md
    "Reference trajectories").

    >>> time_aligned([[0.0], [1.0], [2.0]], [0, 1, 5]).ravel().tolist()
    [0.0, 1.0, 2.0]
    """
    ref = np.asarray(reference, dtype=np.float64)
    idx = np.asarray(t, dtype=np.int64)
    if np.any(idx < 0):
        raise ValueError("step indices must be >= 0")
    aligned: FloatArray = ref[np.minimum(idx, ref.shape[0] - 1)]
    return aligned


def nearest_in_window(
    reference: ArrayLike, states: ArrayLike, t: ArrayLike, window: int
) -> FloatArray:
    """The reference state nearest (L2) to each ``states[i]`` within indices ``[t_i − w, t_i + w]``.

    Window bounds are clipped to ``[0, T*]``; ``window = 0`` is the time-aligned look-up.

    Args:
        reference: ``[T* + 1, F]``.
        states: ``[N, F]`` query states.
        t: ``[N]`` step indices.
        window: w ≥ 0.

    >>> ref = [[0.0], [1.0], [2.0], [3.0]]
    >>> nearest_in_window(ref, [[2.9], [0.2]], [1, 3], window=1).ravel().tolist()
    [2.0, 2.0]
    """
    if window < 0:
        raise ValueError(f"window must be >= 0, got {window}")
    ref = np.asarray(reference, dtype=np.float64)
    query = np.asarray(states, dtype=np.float64)
    idx = np.asarray(t, dtype=np.int64)
    if query.ndim != 2 or idx.shape != (query.shape[0],):
        raise ValueError(f"states must be [N, F] and t [N], got {query.shape} and {idx.shape}")
    if np.any(idx < 0):
        raise ValueError("step indices must be >= 0")
    last = ref.shape[0] - 1
    offsets = np.arange(-window, window + 1)
    candidates = np.clip(np.minimum(idx, last)[:, None] + offsets[None, :], 0, last)  # [N, 2w+1]
    dist = np.linalg.norm(ref[candidates] - query[:, None, :], axis=-1)
    best = candidates[np.arange(len(idx)), np.argmin(dist, axis=1)]
    nearest: FloatArray = ref[best]
    return nearest


class ReferenceSet:
    """The demos of one task as references, with the forward and reverse look-ups.

    Args:
        references: One whole-demo reference per demo (``start_index`` 0, ``seed`` set).
    """

    def __init__(self, references: Sequence[ReferenceTrajectory]) -> None:
        if not references:
            raise ValueError("a ReferenceSet needs at least one reference trajectory")
        dims = {r.states.shape[1] for r in references}
        if len(dims) != 1:
            raise ValueError(f"references have different feature dims {sorted(dims)}")
        self._refs = tuple(
            ReferenceTrajectory(r.states, r.actions, r.seed, demo_id=i, start_index=0)
            for i, r in enumerate(references)
        )
        self._by_seed = {r.seed: i for i, r in enumerate(self._refs) if r.seed is not None}
        self._initial = np.stack([r.states[0] for r in self._refs])

    @classmethod
    def from_features(
        cls,
        features: Sequence[ArrayLike],
        seeds: Sequence[int],
        actions: Sequence[ArrayLike | None] | None = None,
    ) -> ReferenceSet:
        """Build from per-demo feature arrays ``[T_i + 1, F]``, their seeds and actions."""
        if len(features) != len(seeds):
            raise ValueError(f"{len(features)} feature arrays but {len(seeds)} seeds")
        acts = list(actions) if actions is not None else [None] * len(features)
        return cls(
            [
                ReferenceTrajectory(
                    np.asarray(f, dtype=np.float64), None if a is None else np.asarray(a), int(s)
                )
                for f, s, a in zip(features, seeds, acts, strict=True)
            ]
        )

    def __len__(self) -> int:
        return len(self._refs)

    def __getitem__(self, demo_id: int) -> ReferenceTrajectory:
        return self._refs[demo_id]

    @property
    def demo_lengths(self) -> tuple[int, ...]:
        """T_i per demo (for :class:`~bidirpen_ray.curriculum.ReverseCurriculum`)."""
        return tuple(r.length for r in self._refs)

    @property
    def seeds(self) -> tuple[int | None, ...]:
        return tuple(r.seed for r in self._refs)

    def forward(self, seed: int | None, initial_state: ArrayLike) -> ReferenceTrajectory:
        """τ*_F of a forward episode: the demo of ``seed``, else the nearest by φ(s_0)."""
        if seed is not None and seed in self._by_seed:
            return self._refs[self._by_seed[seed]]
        return self._refs[self.nearest_demo(initial_state)]

    def nearest_demo(self, initial_state: ArrayLike) -> int:
        """Index of the demo whose φ(s_0) is nearest (L2) to ``initial_state``."""
        x = np.asarray(initial_state, dtype=np.float64).reshape(-1)
        if x.shape[0] != self._initial.shape[1]:
            raise ValueError(
                f"initial state has {x.shape[0]} features, references have {self._initial.shape[1]}"
            )
        return int(np.argmin(np.linalg.norm(self._initial - x[None, :], axis=1)))

    def reverse(self, demo_id: int, start_index: int) -> ReferenceTrajectory:
        """τ*_R of a reverse episode reset to state ``start_index`` of demo ``demo_id``."""
        if not 0 <= demo_id < len(self._refs):
            raise ValueError(f"demo_id must be in [0, {len(self._refs) - 1}], got {demo_id}")
        return self._refs[demo_id].suffix(start_index)


def grid_reference(env: Any) -> ReferenceTrajectory:
    """The grid maze's current episode reference (BFS path, §III.A) behind the same interface.

    ``env`` is a :class:`~bidirpen_ray.envs.grid_maze.GridMazeEnv` (or a wrapper of one) after
    ``reset``; the reference actions are the path's moves (action indices).
    """
    base = env.unwrapped
    states = np.asarray(base.reference_trajectory(), dtype=np.float64)
    actions = base.reference_actions() if hasattr(base, "reference_actions") else None
    return ReferenceTrajectory(states, None if actions is None else np.asarray(actions))
