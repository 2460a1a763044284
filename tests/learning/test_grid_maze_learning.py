"""PPO learns the paper's 8x8 grid maze (§III.A): success measured on 100 evaluation episodes.

Thresholds are what these budgets reached when measured (closing note of the foundation issue):
baseline 100 % at 60k steps, penalty + bidirectional 95 % at 60k steps (seed 0).
"""

from __future__ import annotations

from pathlib import Path

from bidirpen_ray.config import load_config
from bidirpen_ray.training import train

CONFIG = Path(__file__).resolve().parents[2] / "tune_configs" / "grid_maze.yaml"


def test_baseline_ppo_solves_the_maze(ray_local: None) -> None:
    exp = load_config(
        CONFIG,
        [
            "penalty.enabled=false",
            "curriculum.bidirectional=false",
            "stop.env_steps=60000",
            "tracking.enabled=false",
        ],
    )
    result = train(exp)
    assert result.evaluation.episodes == 100
    assert result.evaluation.success_rate >= 0.9, result.evaluation


def test_penalty_bidirectional_ppo_solves_the_maze(ray_local: None) -> None:
    exp = load_config(CONFIG, ["stop.env_steps=60000", "tracking.enabled=false"])
    assert exp.variant == "penalty_bidirectional"
    result = train(exp)
    assert result.evaluation.episodes == 100
    assert result.evaluation.success_rate >= 0.8, result.evaluation
