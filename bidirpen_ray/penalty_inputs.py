"""The penalty's inputs, read from the env's infos, and p_t from them: one path (§III.B–D, §VI.D).

The per-step penalty (docs/method.md, "Per-step shares and the adjusted reward")::

    p_t = ω_D · (ω_dev · d_t + ω_unused · u_t),   r'_t = r_t − ρ · p_t

is computed in two places. Off-policy algorithms shape each reward on the EnvRunner, one step at a
time (:class:`~bidirpen_ray.envs.penalty_wrapper.PenaltyRewardWrapper`); on-policy ones shape
whole sampled episodes on the learner (:class:`~bidirpen_ray.connectors.penalty_reward_shaping.
PenaltyRewardShaping`). Both run this module, and the env side is its T = 1 case:

1. :func:`check_infos` -- the env reports what the spec needs (one set of branches, one text
   per missing input);
2. :func:`step_inputs` -- the one definition of step t's inputs, :class:`StepInputs`: the
   state it led to (info t + 1) against the time-aligned reference ``s*_k = τ*[min(k, T*)]``,
   k that info's elapsed-step count; A*_t / a*_t of the state it started from (info t) for the
   off-reference term; the never-taken actions, counted once on the episode's last step, for
   ``coverage`` (§III.D). :func:`episode_inputs` applies it to every step of an episode chunk
   (T + 1 infos, T actions); the env wrapper calls it for its one step;
3. :func:`batch_shares` turns B chunks into p ``[B, T]`` with the batched functions of
   :mod:`bidirpen_ray.penalties`; :func:`step_share` turns one step into p_t with their one-step
   forms (the same equations without per-call validation, which costs more than a grid-maze
   step; ``tests/unit/test_penalties.py`` holds the two equal, and
   ``tests/unit/test_penalty_inputs.py`` the two paths).

``reduce: mean`` makes the deviation's episode value a mean. A batch knows its steps: each step
carries ``d_t / n``. A running episode does not: :class:`RunningDeviation` keeps the sum, and the
whole mean lands on the last step. Either way Σ_t p_t = P_total.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from bidirpen_ray import info_keys, penalties
from bidirpen_ray.specs import PenaltySpec

#: Info keys every penalty needs from every reset/step info, whatever its unused-action mode.
REQUIRED_INFO_KEYS: tuple[str, ...] = (
    info_keys.POSITION,
    info_keys.REFERENCE,
    info_keys.ELAPSED_STEPS,
    info_keys.IS_REVERSE,
)


def check_infos(spec: PenaltySpec, info: Mapping[str, Any], *, discrete: bool) -> None:
    """``ValueError`` unless ``info`` (an episode's first info) holds what ``spec`` needs.

    Args:
        spec: The penalty.
        info: A reset info, or the first info of an episode chunk.
        discrete: Whether the action set is discrete (integer action ids).

    Raises:
        ValueError: naming the missing info key, or ``penalty.unused_mode: coverage`` with
            continuous actions; each message says what to change.
    """
    missing = [key for key in REQUIRED_INFO_KEYS if key not in info]
    if missing:
        raise ValueError(
            f"the penalty needs the env to report {missing} in every info (the contract of "
            "bidirpen_ray.info_keys); wrap the task with the curriculum reset wrapper or "
            "set penalty.enabled: false"
        )
    if spec.unused_mode == "coverage":
        if not discrete:
            raise ValueError(
                "penalty.unused_mode 'coverage' needs a discrete action set (§III.D); use "
                "off_reference or none"
            )
        if info_keys.ACTIONS_TAKEN not in info:
            raise ValueError(
                f"penalty.unused_mode 'coverage' needs the env to report "
                f"{info_keys.ACTIONS_TAKEN!r}; use off_reference or none"
            )
    elif spec.unused_mode == "off_reference":
        if discrete and info_keys.OPTIMAL_ACTIONS not in info:
            raise ValueError(
                f"penalty.unused_mode 'off_reference' needs the env to report "
                f"{info_keys.OPTIMAL_ACTIONS!r} (discrete actions); use penalty.unused_mode: "
                "none, or an env that reports it"
            )
        if not discrete and info_keys.REFERENCE_ACTION not in info:
            raise ValueError(
                f"penalty.unused_mode 'off_reference' needs the env to report "
                f"{info_keys.REFERENCE_ACTION!r} (continuous actions: demos recorded in the "
                "env's control mode); use penalty.unused_mode: none, or demos in the training "
                "control mode"
            )


def reference_of(info: Mapping[str, Any]) -> np.ndarray:
    """τ* of the episode an info belongs to, ``float64 [T* + 1, F]``."""
    return np.asarray(info[info_keys.REFERENCE], dtype=np.float64)


class StepInputs(NamedTuple):
    """The penalty's inputs of one step t (see the module docstring).

    Attributes:
        is_reverse: The episode's direction (§III.C), from info t.
        state: φ(s_{t+1}), the deviation features of the state the step led to (info t + 1).
        aligned: s*_k = τ*[min(k, T*)], k the elapsed-step count of info t + 1.
        action: a_t (an action id, or a vector).
        optimal: A*_t of the state the step started from (info t), ``bool [A]``, in discrete
            ``off_reference`` mode; else ``None``.
        reference_action: a*_t of that state (info t), in continuous ``off_reference`` mode;
            else ``None``.
        coverage: C_unused · #never-taken actions on the episode's last step in ``coverage``
            mode (§III.D: counted once, over the whole episode); else ``None``.
        ends_episode: The step ends the episode (terminated or truncated).
    """

    is_reverse: bool
    state: Any
    aligned: np.ndarray
    action: Any
    optimal: Any
    reference_action: Any
    coverage: float | None
    ends_episode: bool


def step_inputs(
    spec: PenaltySpec,
    start: Mapping[str, Any],
    end: Mapping[str, Any],
    action: Any,
    *,
    discrete: bool,
    reference: np.ndarray,
    ends_episode: bool,
) -> StepInputs:
    """The :class:`StepInputs` of the step from info ``start`` by ``action`` to info ``end``.

    Args:
        spec: The penalty.
        start: Info t, of the state the step started from (a reset info for t = 0).
        end: Info t + 1, what the step returned.
        action: a_t.
        discrete: Whether the actions are discrete ids.
        reference: τ* of the episode, as :func:`reference_of` reads it (once per episode).
        ends_episode: The step ends the episode.
    """
    optimal = reference_action = None
    coverage = None
    if spec.unused_mode == "off_reference":
        if discrete:
            optimal = start[info_keys.OPTIMAL_ACTIONS]
        else:
            reference_action = start[info_keys.REFERENCE_ACTION]
    elif spec.unused_mode == "coverage" and ends_episode:
        mask = np.asarray(end[info_keys.ACTIONS_TAKEN], dtype=bool)
        used = np.flatnonzero(mask)
        coverage = float(
            penalties.unused_action_coverage(used[None], len(mask), c_unused=spec.c_unused)[0]
        )
    return StepInputs(
        bool(start[info_keys.IS_REVERSE]),
        end[info_keys.POSITION],
        reference[min(end[info_keys.ELAPSED_STEPS], len(reference) - 1)],
        action,
        optimal,
        reference_action,
        coverage,
        ends_episode,
    )


def episode_inputs(
    spec: PenaltySpec,
    infos: Sequence[Mapping[str, Any]],
    actions: Sequence[Any] | np.ndarray,
    *,
    discrete: bool,
    ends_episode: bool,
) -> list[StepInputs]:
    """:func:`step_inputs` of every step of an episode chunk of ``T = len(actions)`` steps.

    Args:
        spec: The penalty.
        infos: The chunk's ``T + 1`` infos (info t: the state step t started from).
        actions: Its ``T`` actions.
        discrete: Whether the actions are discrete ids.
        ends_episode: The chunk's last step ends the episode.
    """
    reference = reference_of(infos[1])
    last = len(actions) - 1
    return [
        step_inputs(
            spec,
            infos[t],
            infos[t + 1],
            action,
            discrete=discrete,
            reference=reference,
            ends_episode=ends_episode and t == last,
        )
        for t, action in enumerate(actions)
    ]


@dataclass(frozen=True)
class BatchShares:
    """p_t of B chunks and the terms it is made of (padded to ``T = max`` chunk length).

    Attributes:
        per_step: p, ``[B, T]`` (0 on padding).
        deviation: d, ``[B, T]``, before any ``reduce: mean`` division.
        unused: u, the per-step off-reference term ``[B, T]``, or ``None`` in other modes.
        coverage: C per chunk ``[B]`` (0 where none), or ``None`` outside ``coverage`` mode.
        is_reverse: ``bool [B]``.
        mask: ``bool [B, T]``, the valid steps.
    """

    per_step: np.ndarray
    deviation: np.ndarray
    unused: np.ndarray | None
    coverage: np.ndarray | None
    is_reverse: np.ndarray
    mask: np.ndarray

    def episode_deviation(self, spec: PenaltySpec) -> np.ndarray:
        """P_dev per chunk, ``[B]``, reduced as ``spec.reduce`` says (§III.B sum, §VI.C mean)."""
        return penalties.episode_deviation(self.deviation, reduce=spec.reduce, mask=self.mask)

    def episode_unused(self) -> np.ndarray:
        """P_unused per chunk, ``[B]``: the off-reference sum plus the coverage count."""
        total = np.zeros(len(self.is_reverse))
        if self.unused is not None:
            total = total + self.unused.sum(axis=1)
        if self.coverage is not None:
            total = total + self.coverage
        return total


def _stacked(
    episodes: Sequence[Sequence[StepInputs]], field: str, T: int, dtype: Any
) -> np.ndarray:
    """Field ``field`` of every step, ``[B, T, ...]``, zero-padded beyond each episode's end."""
    i = StepInputs._fields.index(field)
    rows = [np.asarray([step[i] for step in steps], dtype=dtype) for steps in episodes]
    out = np.zeros((len(rows), T, *rows[0].shape[1:]), dtype=dtype)
    for b, row in enumerate(rows):
        out[b, : len(row)] = row
    return out


def batch_shares(spec: PenaltySpec, episodes: Sequence[Sequence[StepInputs]]) -> BatchShares:
    """p ``[B, T]`` of B episode chunks (:func:`episode_inputs`), by the batched
    :mod:`bidirpen_ray.penalties` functions.

    Raises:
        ValueError: ``episodes`` is empty, or holds a chunk without steps.
    """
    if not episodes or not all(episodes):
        raise ValueError("batch_shares needs at least one episode chunk, each of at least one step")
    lengths = np.array([len(steps) for steps in episodes])
    T = int(lengths.max())
    mask = np.arange(T)[None, :] < lengths[:, None]
    first = episodes[0][0]
    is_reverse = np.array([steps[0].is_reverse for steps in episodes])
    dev = penalties.deviation_per_step(
        _stacked(episodes, "state", T, np.float64),
        _stacked(episodes, "aligned", T, np.float64),
        norm=spec.norm,
        threshold=spec.threshold,
        mask=mask,
    )
    unused = None
    if first.optimal is not None:
        unused = penalties.unused_action_off_reference_discrete(
            _stacked(episodes, "action", T, np.int64),
            _stacked(episodes, "optimal", T, bool),
            c_unused=spec.c_unused,
            mask=mask,
        )
    elif first.reference_action is not None:
        unused = penalties.unused_action_off_reference_continuous(
            _stacked(episodes, "action", T, np.float64),
            _stacked(episodes, "reference_action", T, np.float64),
            c_unused=spec.c_unused,
            tol=spec.action_tolerance,
            mask=mask,
        )
    coverage = None
    if spec.unused_mode == "coverage":
        coverage = np.array([steps[-1].coverage or 0.0 for steps in episodes])
    per_step = penalties.per_step_shares(
        dev,
        unused,
        coverage,
        is_reverse,
        mask,
        omega_dev=spec.omega_dev,
        omega_unused=spec.omega_unused,
        omega_f=spec.omega_f,
        omega_r=spec.omega_r,
        dev_reduce=spec.reduce,
    )
    return BatchShares(per_step, dev, unused, coverage, is_reverse, mask)


class RunningDeviation:
    """Σ d_t and the step count of the episode so far: ``reduce: mean`` of a running episode."""

    __slots__ = ("steps", "total")

    def __init__(self) -> None:
        self.total = 0.0
        self.steps = 0

    def add(self, dev: float) -> None:
        """Count one more step of deviation ``dev``."""
        self.total += dev
        self.steps += 1

    @property
    def mean(self) -> float:
        """Σ d_t / n over the steps so far (0 before the first; as ``episode_deviation``)."""
        return self.total / self.steps if self.steps else 0.0


class StepShare(NamedTuple):
    """p_t of one step and its terms, as the env wrapper reports them.

    Attributes:
        penalty: p_t (weighted, before ρ).
        deviation: d_t; with ``reduce: mean`` 0, and the episode mean on the last step.
        unused: u_t (with ``coverage``: the episode's count, on its last step).
    """

    penalty: float
    deviation: float
    unused: float


def step_share(spec: PenaltySpec, step: StepInputs, running: RunningDeviation) -> StepShare:
    """p_t of one step: :func:`batch_shares` of one chunk of one step, by the one-step
    functions of :mod:`bidirpen_ray.penalties`.

    Args:
        spec: The penalty.
        step: The step's inputs (:func:`step_inputs`).
        running: The episode's deviation so far (``reduce: mean``); this step is added to it.
    """
    dev = penalties.step_deviation(
        step.state, step.aligned, norm=spec.norm, threshold=spec.threshold
    )
    if spec.reduce == "mean":
        # The episode mean is only known at the end, so all of it lands on the last step.
        running.add(dev)
        dev = running.mean if step.ends_episode else 0.0
    unused = 0.0
    if step.optimal is not None:
        unused = penalties.step_unused_off_reference(
            step.action, step.optimal, c_unused=spec.c_unused
        )
    elif step.reference_action is not None:
        unused = penalties.step_unused_off_reference_continuous(
            step.action, step.reference_action, c_unused=spec.c_unused, tol=spec.action_tolerance
        )
    if step.coverage is not None:
        unused += step.coverage
    p_t = penalties.step_penalty(dev, unused, is_reverse=step.is_reverse, weights=spec)
    return StepShare(p_t, dev, unused)
