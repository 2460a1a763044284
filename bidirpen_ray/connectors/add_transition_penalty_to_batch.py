"""Learner connector: the stored penalty data of replayed transitions as batch columns (§VI.E).

Off-policy placement (docs/method.md "Where the penalty is computed"): the env wrapper
(:class:`~bidirpen_ray.envs.penalty_wrapper.PenaltyRewardWrapper`) shapes every reward on the
EnvRunner side and writes the step's penalty into its info. The replay buffer hands the learner
one-transition n-step episodes ``(o_t, a_t, Σ r', o_{t+n})`` whose two infos are those of o_t and
o_{t+n} -- RLlib 2.60's ``EpisodeReplayBuffer`` keeps both, its ``PrioritizedEpisodeReplayBuffer``
drops them unless ``include_infos=True``, which DQN/SAC's ``training_step`` never passes. So the
SAC-family configs replay from an ``EpisodeReplayBuffer`` (subclass) and this piece reads:

* ``OPTIMAL_ACTIONS``: A*_{s_t}, the optimal-action mask of the state the transition *starts*
  from (the start info; for t = 0 the reset info), ``bool [B, A]``, the input of the §VI.E policy
  term ``Σ_a π(a|s_t) · C_unused · 1(a ∉ A*_{s_t})``;
* ``STEP_PENALTY``: p of the transition's last step (the end info; for n = 1 exactly p_t, before
  ρ), ``float32 [B]``, 0 where the env has no penalty wrapper. The reward column already holds
  r' = r − ρ·p, so this column is only logged (it proves the penalty reached the learner).

It also writes ``IS_REVERSE`` (the start info's direction flag, §III.C; BidirSAC logs Q and the
batch share per direction). Works for whole episodes as well (every step t of an episode of
length T: start info t, end info t + 1). Placed after ``BatchIndividualItems``: see the class.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.connectors.common import BatchIndividualItems
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.utils.annotations import override

from bidirpen_ray import info_keys
from bidirpen_ray.connectors.add_info_column_to_batch import IS_REVERSE, add_direction_column

#: Batch column: A*_{s_t} of each transition's start state, ``bool [B, A]`` (named as its info).
OPTIMAL_ACTIONS = info_keys.OPTIMAL_ACTIONS
#: Batch column: a*_t of each transition's start state (continuous actions), ``float32 [B, D]``.
REFERENCE_ACTION = info_keys.REFERENCE_ACTION
#: Batch column: the stored per-step penalty p of each transition (before ρ), ``float32 [B]``,
#: from the info :data:`~bidirpen_ray.info_keys.STEP_PENALTY` that
#: :class:`~bidirpen_ray.envs.penalty_wrapper.PenaltyRewardWrapper` writes.
STEP_PENALTY = "step_penalty"
#: The direction column's reader (the same key, dtype and default as PPO's per-episode piece).
_DIRECTION = add_direction_column()


class AddTransitionPenaltyToBatch(ConnectorV2):
    """Write ``STEP_PENALTY``, ``IS_REVERSE`` and (optional) ``OPTIMAL_ACTIONS`` /
    ``REFERENCE_ACTION`` for every replayed transition, as finished batch columns.

    Placed *after* ``BatchIndividualItems`` (:meth:`insert_into`): it reads every episode's
    infos in one pass and writes each column as one array, instead of one
    ``add_n_batch_items`` per episode and column that ``BatchIndividualItems`` then stitches
    together -- for SAC's 256 one-transition episodes per update that per-episode path cost
    about a quarter of the learner update (docs/experiments/2026-12-12-penalty-overhead.md,
    "BidirSAC's learner connector, and what the benchmark timed (2026-12-24)"; current ratios:
    docs/benchmarks.md, "Penalty overhead against stock RLlib"). RLlib's own learner connector is
    per-episode Python too; this piece only keeps ours off that path. Rows are in
    ``BatchIndividualItems``' order: episodes grouped by id in order of first appearance (RLlib
    concatenates the rows of one id; in SAC's learner pipeline
    ``AddObservationsFromEpisodesToBatch`` has made every id unique by then, so that is the order of
    the episode list), checked against the batched rewards column.

    Args:
        input_observation_space: Passed to ``ConnectorV2``.
        input_action_space: Passed to ``ConnectorV2``.
        num_actions: |A| of the discrete action set; ``None`` (continuous actions, or no policy
            penalty) skips the ``OPTIMAL_ACTIONS`` column.
        action_dim: D of a continuous action space whose policy term is on: also write
            ``REFERENCE_ACTION`` (a*_t of the start info); ``None`` skips it.

    Raises:
        ValueError: at call time, when ``num_actions`` is set and a start info lacks
            ``optimal_actions`` or holds a mask of another length (the env does not implement
            the penalty info contract of :mod:`bidirpen_ray.info_keys`).
        RuntimeError: at call time, when the episodes hold another number of rows than the
            batch (the piece is not placed after ``BatchIndividualItems`` of these episodes).
    """

    def __init__(
        self,
        input_observation_space: Any = None,
        input_action_space: Any = None,
        *,
        num_actions: int | None = None,
        action_dim: int | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self.num_actions = num_actions
        self.action_dim = action_dim

    def insert_into(self, pipeline: Any) -> None:
        """Insert this piece into a learner connector ``pipeline``, after its batching."""
        pipeline.insert_after(BatchIndividualItems, self)

    @override(ConnectorV2)
    def __call__(
        self,
        *,
        rl_module: Any,
        batch: dict[str, Any],
        episodes: list[Any],
        explore: bool | None = None,
        shared_data: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> Any:
        by_id: dict[Any, list[Any]] = {}
        for episode in self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False):
            by_id.setdefault(episode.id_, []).append(episode)
        start_infos: list[dict[str, Any]] = []
        end_infos: list[dict[str, Any]] = []
        for group in by_id.values():
            for episode in group:
                n = len(episode)
                infos = episode.get_infos(slice(0, n + 1))
                start_infos.extend(infos[:n])
                end_infos.extend(infos[1:])
        columns = batch.get(DEFAULT_MODULE_ID, batch)
        rewards = columns.get(Columns.REWARDS)
        if not isinstance(rewards, np.ndarray) or len(start_infos) != len(rewards):
            raise RuntimeError(
                f"AddTransitionPenaltyToBatch: the episodes hold {len(start_infos)} transitions "
                f"but the batch has no batched rewards column of that length (got "
                f"{type(rewards).__name__}); insert the piece right after BatchIndividualItems"
            )
        rows = len(rewards)
        columns[STEP_PENALTY] = np.fromiter(
            (info.get(info_keys.STEP_PENALTY, 0.0) for info in end_infos), np.float32, rows
        )
        columns[IS_REVERSE] = _DIRECTION.values(start_infos)
        if self.num_actions is not None:
            columns[OPTIMAL_ACTIONS] = stack_start_infos(
                start_infos, OPTIMAL_ACTIONS, (self.num_actions,), bool, "A*_s from the env"
            )
        if self.action_dim is not None:
            columns[REFERENCE_ACTION] = stack_start_infos(
                start_infos,
                REFERENCE_ACTION,
                (self.action_dim,),
                np.float32,
                "a*_t from the demos (penalty on, a demo file)",
            )
        return batch


def stack_start_infos(
    infos: list[dict[str, Any]], key: str, shape: tuple[int, ...], dtype: Any, source: str
) -> np.ndarray:
    """``info[key]`` of every transition's start info, stacked ``[len(infos), *shape]``: the
    inputs of the §VI.E policy term (A*_s masks, a*_t reference actions).

    Raises:
        ValueError: an info lacks ``key`` (the message names ``source``, where it comes from)
            or holds a value of another shape.
    """
    out = np.zeros((len(infos), *shape), dtype=dtype)
    for i, info in enumerate(infos):
        if key not in info:
            raise ValueError(
                f"a transition's start info has no {key!r} (keys: {sorted(info)}); the SAC "
                f"policy penalty (§VI.E) needs {source}. Use an env and demos that report it, "
                "or set algorithm.sac.policy_penalty: false to keep the reward term only"
            )
        value = np.asarray(info[key], dtype=dtype)
        if value.shape != shape:
            raise ValueError(f"{key!r} must have shape {shape}, got {value.shape}")
        out[i] = value
    return out
