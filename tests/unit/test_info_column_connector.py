"""The generic info-to-column learner connector: row t reads info t (§III.C, §VI.B)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.utils.postprocessing.episodes import add_one_ts_to_episodes_and_truncate

from bidirpen_ray import info_keys
from bidirpen_ray.connectors import (
    IS_DEMO,
    IS_REVERSE,
    AddInfoColumnToBatch,
    add_demo_flag_column,
    add_direction_column,
)


def episode(infos: list[dict[str, Any]], lookback: int = 0) -> SingleAgentEpisode:
    """An episode of ``len(infos) - 1 - lookback`` steps with the given infos."""
    steps = len(infos) - 1
    return SingleAgentEpisode(
        observations=[np.zeros(2, dtype=np.float32)] * len(infos),
        infos=infos,
        actions=[0] * steps,
        rewards=[0.0] * steps,
        len_lookback_buffer=lookback,
    ).to_numpy()


def column(piece: AddInfoColumnToBatch, episodes: list[SingleAgentEpisode]) -> list[np.ndarray]:
    """The piece's column, one array per episode, in episode order."""
    batch: dict[str, Any] = {}
    piece(rl_module=None, batch=batch, episodes=episodes)
    per_episode = batch[piece.column]
    return [np.concatenate(per_episode[(ep.id_,)]) for ep in episodes]


def test_direction_column_flags_every_row_of_reverse_episodes_only() -> None:
    forward = episode([{info_keys.IS_REVERSE: False}] * 4)
    reverse = episode([{info_keys.IS_REVERSE: True}] * 6)
    rows_f, rows_r = column(add_direction_column(), [forward, reverse])
    assert rows_f.dtype == np.float32
    np.testing.assert_array_equal(rows_f, np.zeros(3, np.float32))
    np.testing.assert_array_equal(rows_r, np.ones(5, np.float32))


def test_row_t_reads_info_t_after_the_lookback() -> None:
    # Values that differ per step expose any off-by-one: lookback info 0 is skipped, and row t
    # reads info t (the transition's start info), never t + 1.
    infos = [{"k": float(10 * i)} for i in range(6)]
    piece = AddInfoColumnToBatch(info_key="k", column="c", dtype=np.float64, missing=-1.0)
    (rows,) = column(piece, [episode(infos, lookback=1)])
    np.testing.assert_array_equal(rows, [10.0, 20.0, 30.0, 40.0])


def test_missing_key_gives_the_missing_value() -> None:
    online = episode([{}] * 3)
    demo = episode([{info_keys.IS_DEMO: True}] * 3)
    rows_online, rows_demo = column(add_demo_flag_column(), [online, demo])
    assert add_demo_flag_column().column == IS_DEMO == "is_demo"
    np.testing.assert_array_equal(rows_online, [0.0, 0.0])
    np.testing.assert_array_equal(rows_demo, [1.0, 1.0])


def test_ppo_bootstrap_step_gets_a_row_with_the_episode_value() -> None:
    # PPO appends one bootstrap step (a copy of the last info) before this piece runs.
    ep = episode([{info_keys.IS_REVERSE: True}] * 4)
    add_one_ts_to_episodes_and_truncate([ep])
    (rows,) = column(add_direction_column(), [ep])
    assert add_direction_column().column == IS_REVERSE == "is_reverse"
    np.testing.assert_array_equal(rows, np.ones(4, np.float32))


@pytest.mark.parametrize(("info_key", "column_name"), [("", "c"), ("k", "")])
def test_empty_names_are_rejected(info_key: str, column_name: str) -> None:
    with pytest.raises(ValueError, match="non-empty"):
        AddInfoColumnToBatch(info_key=info_key, column=column_name, dtype=np.float32, missing=0)


def test_end_info_rows_read_the_info_each_step_returned() -> None:
    infos = [{"p": float(i)} for i in range(4)]
    piece = AddInfoColumnToBatch(
        info_key="p", column="c", dtype=np.float32, missing=0.0, step_info="end"
    )
    (rows,) = column(piece, [episode(infos)])
    np.testing.assert_array_equal(rows, [1.0, 2.0, 3.0])


def test_unknown_step_info_names_the_allowed_values() -> None:
    with pytest.raises(ValueError, match=r"step_info must be one of \['end', 'start'\]"):
        AddInfoColumnToBatch(
            info_key="k",
            column="c",
            dtype=np.float32,
            missing=0,
            step_info="middle",  # type: ignore[arg-type]
        )
