"""TD-MPC2 learns to push the cube on PushCube-v1 within 3000 env steps (the TD-MPC2 CI test).

The ``baseline`` configuration of ``tune_configs/pushcube_tdmpc2.yaml`` (dense reward,
``pd_ee_delta_pos``, the small CPU model and MPPI of docs/method.md "TD-MPC2") at the CI sizes of
:data:`CI_SETTINGS`: 500 uniform seed steps, 250 pre-training updates, then planning with 0.5
updates per env step, to 3000 env steps; each of three seeds ends with the protocol's
evaluation (:data:`EPISODES` planned episodes from the task's ordinary initial states, 50 steps).

Thresholds from six measured runs (docs/experiments/2026-12-16-learning-test-thresholds.md,
"TD-MPC2 PushCube learning test"), Intel Xeon 2.60GHz 2-core, beside other CPU-bound runs (no other
processor kind measured yet). Success over 20 episodes: 0.35 / 0.20 / 0.15 (probe, seeds 0-2) and
0.00 / 0.15 / 0.30 (this test); mean return 22.2 / 17.7 / 21.5 and 29.3 / 25.3 / 21.6. Uniform
random actions: 0 of 60 episodes solved, return 13.2 (20-episode means 13.0-13.4). One seed in six
solved nothing, and training on CPU does not repeat across processor kinds, so the test asserts on
all seeds together with margin: at least :data:`MIN_SOLVED` of the 60 episodes solved (measured 14
and 9), a mean return of at least :data:`MEAN_RETURN` (measured 20.5 and 25.4), and
:data:`SEEDS_ABOVE_RANDOM` seeds above :data:`SEED_RETURN` (measured: all six), so that no single
lucky seed carries it.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from support import train_success_over_seeds

pytestmark = pytest.mark.learning

REPO = Path(__file__).resolve().parents[2]
SEEDS = (0, 1, 2)
EPISODES = 20
#: The sizes the thresholds were measured with (training episodes ending on success and 6 MPPI
#: iterations, as the six measured runs had, whatever the shipped config says).
CI_SETTINGS = (
    "env.terminate_on_success=true",
    "algorithm.tdmpc2.iterations=6",
    "algorithm.tdmpc2.seed_steps=500",
    "stop.env_steps=3000",
    "evaluation.interval_env_steps=null",
)
#: Evaluation episodes solved over all seeds together (random actions: 0 of 60).
MIN_SOLVED = 3
#: The seeds' mean evaluation return (random actions: 13.2).
MEAN_RETURN = 17.0
#: At least this many seeds must each reach :data:`SEED_RETURN`.
SEEDS_ABOVE_RANDOM = 2
SEED_RETURN = 15.0


def test_tdmpc2_learns_to_push_the_cube_over_seeds(tmp_path: Path) -> None:
    results = train_success_over_seeds(
        REPO / "tune_configs" / "pushcube_tdmpc2.yaml",
        [f"evaluation.episodes={EPISODES}", *CI_SETTINGS],
        args=("--variant", "baseline"),
        seeds=SEEDS,
        episodes=EPISODES,
        root=tmp_path,
        timeout=2400,
    )
    solved = round(sum(r.success for r in results.values()) * EPISODES)
    assert solved >= MIN_SOLVED, f"{solved} episodes solved; per seed {results}"
    mean_return = sum(r.return_mean for r in results.values()) / len(results)
    assert mean_return >= MEAN_RETURN, f"mean return {mean_return:.1f}; per seed {results}"
    above = [seed for seed, r in results.items() if r.return_mean >= SEED_RETURN]
    assert len(above) >= SEEDS_ABOVE_RANDOM, f"per seed {results}"
