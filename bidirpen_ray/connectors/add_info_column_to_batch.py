"""Learner connector: one info key of every timestep as a batch column.

The learners need per-row flags that only the env's infos carry: the episode's direction
(§III.C: the dual-value PPO learner trains V_F on forward and V_R on reverse episodes; BidirSAC
logs per-direction Q values) and whether a transition comes from a demonstration (RLPD's
symmetric sampling, §VI.B: the learner measures the share of demo transitions it actually
trained on). Both are the same operation -- read ``info[info_key]`` of each row's start info and
write it as ``column`` -- so one piece does it, configured per use.

Placed before ``BatchIndividualItems``, where columns are still per-episode lists that the
batching piece turns into aligned rows. With ``step_info="start"`` row t of an episode reads
info t (the info of o_t): for a replayed one-transition n-step episode that is the transition's
start info, and for PPO's episodes, which get their bootstrap step appended before this piece
runs, the appended step reads the copy of the last info that RLlib adds with it. With
``step_info="end"`` row t reads info t + 1 (what step t's env step returned).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from numpy.typing import DTypeLike
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.utils.annotations import override

from bidirpen_ray import info_keys

#: Batch column: 1.0 for rows of reverse episodes, 0.0 for forward ones, ``float32 [B]``.
IS_REVERSE = "is_reverse"
#: Batch column: 1.0 for demonstration transitions, 0.0 for online ones, ``float32 [B]``.
IS_DEMO = "is_demo"

StepInfo = Literal["start", "end"]
#: Info offset of row t per ``step_info``: info t (start) or info t + 1 (end).
_INFO_OFFSET: dict[str, int] = {"start": 0, "end": 1}


class AddInfoColumnToBatch(ConnectorV2):
    """Write ``info[info_key]`` of every timestep of every episode as the batch column ``column``.

    Args:
        input_observation_space: Passed to ``ConnectorV2``.
        input_action_space: Passed to ``ConnectorV2``.
        info_key: The info key to read (one of :mod:`bidirpen_ray.info_keys`).
        column: The batch column to write.
        dtype: The column's numpy dtype (bools become 0.0/1.0 under a float dtype).
        missing: The value of a row whose info lacks ``info_key`` (e.g. ``False``: online
            transitions carry no demo flag).
        step_info: Which info row t reads: ``"start"`` (info t, the default) or ``"end"``
            (info t + 1).

    Raises:
        ValueError: at construction, when ``info_key`` or ``column`` is empty or ``step_info``
            is not one of ``"start"``, ``"end"``.
    """

    def __init__(
        self,
        input_observation_space: Any = None,
        input_action_space: Any = None,
        *,
        info_key: str,
        column: str,
        dtype: DTypeLike,
        missing: Any,
        step_info: StepInfo = "start",
        **kwargs: Any,
    ) -> None:
        super().__init__(input_observation_space, input_action_space, **kwargs)
        if not info_key:
            raise ValueError("AddInfoColumnToBatch: info_key must be a non-empty info key")
        if not column:
            raise ValueError("AddInfoColumnToBatch: column must be a non-empty column name")
        if step_info not in _INFO_OFFSET:
            raise ValueError(
                f"AddInfoColumnToBatch: step_info must be one of {sorted(_INFO_OFFSET)}, "
                f"got {step_info!r}"
            )
        self.info_key = info_key
        self.column = column
        self.dtype = np.dtype(dtype)
        self.missing = missing
        self.step_info = step_info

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
        offset = _INFO_OFFSET[self.step_info]
        for episode in self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False):
            n = len(episode)
            self.add_n_batch_items(
                batch,
                self.column,
                items_to_add=self.values(episode.get_infos(slice(offset, n + offset))),
                num_items=n,
                single_agent_episode=episode,
            )
        return batch

    def values(self, infos: list[dict[str, Any]]) -> np.ndarray:
        """``info[info_key]`` (``missing`` where absent) of each of ``infos``, as the column's
        dtype; also what :class:`~bidirpen_ray.connectors.add_transition_penalty_to_batch.
        AddTransitionPenaltyToBatch` writes for the direction after RLlib's batching."""
        return np.asarray([info.get(self.info_key, self.missing) for info in infos], self.dtype)


def add_direction_column() -> AddInfoColumnToBatch:
    """The piece that writes :data:`IS_REVERSE` from ``info_keys.IS_REVERSE`` (§III.C)."""
    return AddInfoColumnToBatch(
        info_key=info_keys.IS_REVERSE, column=IS_REVERSE, dtype=np.float32, missing=False
    )


def add_demo_flag_column() -> AddInfoColumnToBatch:
    """The piece that writes :data:`IS_DEMO` from ``info_keys.IS_DEMO`` (RLPD, §VI.B)."""
    return AddInfoColumnToBatch(
        info_key=info_keys.IS_DEMO, column=IS_DEMO, dtype=np.float32, missing=False
    )
