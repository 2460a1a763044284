"""SAC (§VI.E) learns the open 5x5 grid maze (§III.D) with penalty + bidirectional learning,
measured over several seeds.

Success = the protocol's 100 deterministic evaluation episodes from the ordinary initial
distribution (random forward starts ≥ 4 moves from the goal) after a fixed budget of env steps
(`tune_configs/grid_maze_5x5_sac.yaml`). Seeds 0-2 train as one ablation job (two trials at a
time); the threshold applies to their mean and sits below the lowest single run ever measured
(0.84).

Measured (`bidirpen ablate`, Intel Xeon 2-core VM, 2026-12-16, runs recorded in MLflow): at
4,000 steps seeds 0-3 each gave 1.00 (mean episode length 4.2-4.9; the optimum is ≥ 4), at 6,000
steps seeds 0-4 each gave 1.00; about 200 s per trial at 4,000 steps, two trials at a time.
Earlier, on an AMD EPYC VM: 1.00, 0.95, 1.00, 1.00, 1.00 (seeds 0-4) at 4,000 steps, and a
fresh-clone CI run got 0.84 for seed 0 at 4,000 steps (seed 0 did not repeat run to run there).
With reverse starts from the curriculum wrapper (RFCL over the BFS demos; `bidirpen
train --algo sac --variant penalty_bidirectional --seed s`, 2-core dev VM): seeds 0-2 gave 1.00
each at 4,000 steps. Since a seeded run repeats on one machine (seeded replay, 100-step
iterations; commit 274ba3f): seeds 0-2 gave 1.00, 1.00, 1.00 in each of two runs of this test's
job (AMD EPYC, 2026-12-24; the test itself took 172 s in a fresh clone).
"""

from __future__ import annotations

import statistics
from pathlib import Path

from support import success_over_seeds

CONFIG = Path(__file__).resolve().parents[2] / "tune_configs" / "grid_maze_5x5_sac.yaml"
SEEDS = [0, 1, 2]
BUDGET = 4_000
THRESHOLD = 0.8


def test_penalty_bidirectional_sac_solves_the_5x5_maze_over_seeds(
    ray_local: None, tmp_path: Path
) -> None:
    rates = success_over_seeds(
        CONFIG,
        [f"stop.env_steps={BUDGET}", "evaluation.episodes=100"],
        algorithm="sac",
        variants=["penalty_bidirectional"],
        seeds=SEEDS,
        storage=tmp_path,
    )["penalty_bidirectional"]
    assert statistics.mean(rates.values()) >= THRESHOLD, rates
