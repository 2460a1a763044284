"""BidirSAC's replayed-transition columns (§VI.E), written after RLlib's own batching.

The piece reads p, the direction, A*_s and a* from each replayed transition's infos and writes
them as finished columns, so its rows must line up with the rows RLlib's own pieces built:
``BatchIndividualItems`` concatenates the rows of one episode id, and two transitions sampled
from one stored episode share its id. Each test runs RLlib's real learner pieces over
one-transition episodes whose infos encode their own reward, so a row that reads another
transition's info shows as a mismatch with RLlib's reward column.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from ray.rllib.connectors.common import AddObservationsFromEpisodesToBatch, BatchIndividualItems
from ray.rllib.connectors.learner import (
    AddColumnsFromEpisodesToTrainBatch,
    LearnerConnectorPipeline,
)
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from bidirpen_ray import info_keys
from bidirpen_ray.connectors import IS_REVERSE
from bidirpen_ray.connectors.add_transition_penalty_to_batch import (
    OPTIMAL_ACTIONS,
    REFERENCE_ACTION,
    STEP_PENALTY,
    AddTransitionPenaltyToBatch,
)

NUM_ACTIONS = 4


def transition(episode_id: str, reward: float) -> SingleAgentEpisode:
    """A one-transition episode (as replay samples them) whose infos derive from ``reward``:
    end info p = 10·r; start info reverse iff r > 0.5, A*_s = one-hot of int(4r), a* = (r, −r).
    """
    start = {
        info_keys.IS_REVERSE: reward > 0.5,
        info_keys.OPTIMAL_ACTIONS: np.eye(NUM_ACTIONS, dtype=bool)[int(NUM_ACTIONS * reward)],
        info_keys.REFERENCE_ACTION: np.array([reward, -reward], dtype=np.float32),
    }
    end = {info_keys.STEP_PENALTY: 10.0 * reward}
    return SingleAgentEpisode(
        id_=episode_id,
        observations=[np.full(2, reward, np.float32), np.zeros(2, np.float32)],
        infos=[start, end],
        actions=[0],
        rewards=[reward],
        len_lookback_buffer=0,
    ).to_numpy()


def run_pipeline(
    episodes: list[SingleAgentEpisode],
    piece: AddTransitionPenaltyToBatch,
    *,
    with_observations: bool = True,
) -> dict[str, Any]:
    """RLlib's learner pieces of SAC's pipeline (the observations piece optional), then
    ``piece`` where it goes."""
    pieces: list[Any] = [AddColumnsFromEpisodesToTrainBatch(), BatchIndividualItems()]
    if with_observations:
        pieces.insert(0, AddObservationsFromEpisodesToBatch(as_learner_connector=True))
    pipeline = LearnerConnectorPipeline(connectors=pieces)
    piece.insert_into(pipeline)
    return pipeline(rl_module=None, batch={}, episodes=episodes, shared_data={})


@pytest.mark.parametrize(
    ("with_observations", "expected_rows"),
    [
        # SAC's pipeline: the observations piece renames the ids apart (``a`` -> ``a_0``, ...),
        # so rows follow the episode list.
        (True, [0.1, 0.7, 0.3, 0.9, 0.55]),
        # Without it the ids repeat and RLlib groups the rows of one id: a0, a1, b0, b1, c.
        (False, [0.1, 0.3, 0.7, 0.55, 0.9]),
    ],
)
def test_columns_line_up_with_rllibs_rows_when_episode_ids_repeat(
    with_observations: bool, expected_rows: list[float]
) -> None:
    # "a" and "b" are each sampled twice, interleaved with each other.
    rewards = {"a0": 0.1, "b0": 0.7, "a1": 0.3, "c": 0.9, "b1": 0.55}
    episodes = [transition(name[0], r) for name, r in rewards.items()]
    batch = run_pipeline(
        episodes,
        AddTransitionPenaltyToBatch(num_actions=NUM_ACTIONS, action_dim=2),
        with_observations=with_observations,
    )
    rows = np.asarray(batch[Columns.REWARDS])
    np.testing.assert_allclose(rows, expected_rows)  # RLlib's own order
    np.testing.assert_allclose(batch[STEP_PENALTY], 10.0 * rows, rtol=1e-6)
    assert batch[STEP_PENALTY].dtype == np.float32
    np.testing.assert_array_equal(batch[IS_REVERSE], (rows > 0.5).astype(np.float32))
    assert batch[IS_REVERSE].dtype == np.float32
    np.testing.assert_array_equal(
        batch[OPTIMAL_ACTIONS], np.eye(NUM_ACTIONS, dtype=bool)[(NUM_ACTIONS * rows).astype(int)]
    )
    np.testing.assert_allclose(batch[REFERENCE_ACTION], np.stack([rows, -rows], axis=1))
    if with_observations:
        np.testing.assert_allclose(np.asarray(batch[Columns.OBS])[:, 0], rows)


def test_optional_columns_are_left_out_and_a_missing_penalty_reads_zero() -> None:
    episodes = [transition("a", 0.2), transition("b", 0.8)]
    for episode in episodes:
        episode.infos[-1] = {}  # an env without the penalty wrapper
    batch = run_pipeline(episodes, AddTransitionPenaltyToBatch())
    np.testing.assert_array_equal(batch[STEP_PENALTY], [0.0, 0.0])
    np.testing.assert_array_equal(batch[IS_REVERSE], [0.0, 1.0])
    assert OPTIMAL_ACTIONS not in batch
    assert REFERENCE_ACTION not in batch


def test_a_start_info_without_the_mask_names_the_key_and_the_fix() -> None:
    episode = transition("a", 0.2)
    del episode.infos[0][info_keys.OPTIMAL_ACTIONS]
    with pytest.raises(ValueError, match=r"optimal_actions.*policy_penalty: false"):
        run_pipeline([episode], AddTransitionPenaltyToBatch(num_actions=NUM_ACTIONS))


def test_placed_before_the_batching_it_refuses_instead_of_misaligning() -> None:
    pipeline = LearnerConnectorPipeline(
        connectors=[AddColumnsFromEpisodesToTrainBatch(), BatchIndividualItems()]
    )
    pipeline.insert_before(BatchIndividualItems, AddTransitionPenaltyToBatch())
    with pytest.raises(RuntimeError, match="after BatchIndividualItems"):
        pipeline(rl_module=None, batch={}, episodes=[transition("a", 0.2)], shared_data={})
