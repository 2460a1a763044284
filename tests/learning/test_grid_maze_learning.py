"""PPO learns the paper's 8x8 grid maze (§III.A), measured over several seeds.

Success = the protocol's 100 deterministic evaluation episodes after 60k env steps
(`tune_configs/grid_maze.yaml`). One ablation job trains baseline and penalty + bidirectional PPO
on seeds 0-2 (two trials at a time); the thresholds apply to each variant's mean over the seeds.

Measured (`bidirpen ablate`, 60k steps, Intel Xeon 2-core VM, 2026-12-16; config and runs
recorded in MLflow):

* baseline: 1.00 on each of seeds 0-4;
* penalty + bidirectional, reverse starts from the curriculum wrapper (RFCL over the BFS demos;
  `bidirpen train --variant penalty_bidirectional --seed s`, 2-core dev VM): seeds 0-2
  gave 1.00, 1.00, 1.00. With the earlier ``reverse_step`` episodes (start at the goal, inverted
  moves): seeds 0-9 gave 0.41, 0.90, 0.90, 0.96, 0.52, 0.25, 0.85, 0.88, 0.72,
  0.43 (mean 0.68, sample sd 0.26); seeds 0-2 here: mean 0.74. On an AMD EPYC VM seed 0 gave 0.99.
  The stochastic training policy's forward success at the end was 1.0 in 7 of those 10 runs
  (0.97, 0.75, 0.45 in the others); the deterministic (argmax) evaluation policy runs into the
  time limit from some start cells (mean evaluation episode length 40.8 at 0.41 success, 15.2 at
  0.96). At 100k steps seeds 0-3 gave 0.96, 0.73, 0.95, 0.89.
* an untrained policy: 0.0 for both variants on each of seeds 0-4.

Thresholds sit below the worst 3-seed mean of the measured runs (penalty + bidirectional: 0.36
for the three lowest seeds, threshold 0.3; baseline: 1.0, threshold 0.9) and well above an
untrained policy, so the test proves learning without depending on the processor.
"""

from __future__ import annotations

import statistics
from pathlib import Path

import pytest
from support import success_over_seeds

CONFIG = Path(__file__).resolve().parents[2] / "tune_configs" / "grid_maze.yaml"
SEEDS = [0, 1, 2]
THRESHOLDS = {"baseline": 0.9, "penalty_bidirectional": 0.3}


@pytest.fixture(scope="module")
def maze_success(ray_local: None, tmp_path_factory: pytest.TempPathFactory) -> dict:
    return success_over_seeds(
        CONFIG,
        ["stop.env_steps=60000", "evaluation.episodes=100"],
        algorithm="ppo",
        variants=list(THRESHOLDS),
        seeds=SEEDS,
        storage=tmp_path_factory.mktemp("maze-seeds"),
    )


@pytest.mark.parametrize("variant", list(THRESHOLDS))
def test_ppo_solves_the_maze_over_seeds(maze_success: dict, variant: str) -> None:
    rates = maze_success[variant]
    assert statistics.mean(rates.values()) >= THRESHOLDS[variant], rates
