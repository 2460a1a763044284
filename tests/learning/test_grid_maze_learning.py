"""PPO learns the paper's 8x8 grid maze (§III.A): success measured on 100 evaluation episodes.

Thresholds sit below what these budgets reached when measured (seed 0, 2-core machine):
baseline 100 % at 60k steps; penalty + bidirectional (dual critic on its own encoder) 99 % at 60k
steps. The training curve of the latter reached forward success 1.0 at ≈ 44k steps.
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
    assert result.evaluation.success_rate >= 0.9, result.evaluation
