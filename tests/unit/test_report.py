"""Table I from trial records: means, bootstrap intervals, markdown."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bidirpen_ray.tracking.report import (
    TrialRecord,
    bootstrap_interval,
    heatmap,
    table_i,
    table_markdown,
)


@given(st.lists(st.floats(0, 1), min_size=2, max_size=12))
def test_bootstrap_interval_brackets_the_mean_within_the_range(values: list[float]) -> None:
    low, high = bootstrap_interval(values, resamples=2000)
    mean = float(np.mean(values))
    assert min(values) - 1e-12 <= low <= mean + 1e-9
    assert mean - 1e-9 <= high <= max(values) + 1e-12


def test_bootstrap_is_seeded_and_degenerate_cases() -> None:
    assert bootstrap_interval([0.2, 0.9, 0.5]) == bootstrap_interval([0.2, 0.9, 0.5])
    assert bootstrap_interval([0.7]) == (0.7, 0.7)
    assert bootstrap_interval([0.5, 0.5, 0.5]) == (0.5, 0.5)
    with pytest.raises(ValueError, match="at least one"):
        bootstrap_interval([])


def _records() -> list[TrialRecord]:
    rows = []
    for algo, variant, seed, success in [
        ("ppo", "baseline", 0, 0.8),
        ("ppo", "baseline", 1, 1.0),
        ("ppo", "penalty_bidirectional", 0, 0.9),
        ("ppo", "penalty_bidirectional", 1, None),  # not evaluated: left out
        ("sac", "penalty", 0, 0.5),
    ]:
        rows.append(TrialRecord(f"{algo}{variant}{seed}", algo, variant, seed, success))
    return rows


def test_table_rows_are_algorithms_and_cells_count_evaluated_seeds() -> None:
    table = table_i(_records())
    assert list(table) == ["ppo", "sac"]
    assert table["ppo"]["baseline"].mean == pytest.approx(0.9)
    assert table["ppo"]["baseline"].n == 2
    assert table["ppo"]["penalty_bidirectional"].n == 1
    assert "bidirectional" not in table["ppo"]
    markdown = table_markdown(table)
    assert markdown.splitlines()[0].startswith("| Algorithm | Baseline | w/ Penalty |")
    assert "| PPO | 90.0% [80.0, 100.0] (n=2) | – | – | 90.0% [90.0, 90.0] (n=1) |" in markdown


def test_heatmap_is_written(tmp_path) -> None:  # type: ignore[no-untyped-def]
    table = table_i(_records())
    path = heatmap("ppo", table["ppo"], tmp_path / "h.png")
    assert path.stat().st_size > 1000
