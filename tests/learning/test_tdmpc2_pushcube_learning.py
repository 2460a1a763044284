"""TD-MPC2 learns to push the cube on PushCube-v1 within 3000 env steps (issue #16's CI test).

The ``baseline`` configuration of ``tune_configs/pushcube_tdmpc2.yaml`` (dense reward,
``pd_ee_delta_pos``, the small CPU model and MPPI of README "Method") at the CI sizes of
:data:`CI_SETTINGS`: 500 uniform seed steps, 250 pre-training updates, then planning with 0.5
updates per env step, to 3000 env steps; each of three seeds ends with the protocol's
evaluation (:data:`EPISODES` planned episodes from the task's ordinary initial states, 50 steps).

Threshold from measured runs (docs/benchmarks.md, "Issue 16: the TD-MPC2 learning test"),
AMD EPYC 2-core, beside the full test suite: final success 0.35 / 0.20 / 0.15 over 20 episodes
for seeds 0-2 (mean 0.23; return 22.2 / 17.7 / 21.5), where uniform random actions solved 0 of 60
episodes (return 13.2). The runs' own 10-episode evaluations on the way (1000 / 2000 / 3000 steps:
0.0 / 0.1 / 0.4, 0.0 / 0.3 / 0.4, 0.7 / 0.3 / 0.1) show how much one seed swings, and training on
CPU does not repeat across processor kinds, so the test asserts the seeds' mean with margin
(0.10) and that at least two seeds solve an episode.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from support import train_success_over_seeds

pytestmark = pytest.mark.learning

REPO = Path(__file__).resolve().parents[2]
SEEDS = (0, 1, 2)
EPISODES = 20
#: The sizes the threshold was measured with.
CI_SETTINGS = (
    "algorithm.tdmpc2.seed_steps=500",
    "stop.env_steps=3000",
    "evaluation.interval_env_steps=null",
)
#: The seeds' mean success must reach this, and at least :data:`SEEDS_THAT_SUCCEED` seeds
#: must solve at least one evaluation episode.
MEAN_THRESHOLD = 0.1
SEEDS_THAT_SUCCEED = 2


def test_tdmpc2_learns_to_push_the_cube_over_seeds(tmp_path: Path) -> None:
    success = train_success_over_seeds(
        REPO / "tune_configs" / "pushcube_tdmpc2.yaml",
        [f"evaluation.episodes={EPISODES}", *CI_SETTINGS],
        args=("--variant", "baseline"),
        seeds=SEEDS,
        episodes=EPISODES,
        root=tmp_path,
        timeout=2400,
    )
    mean = sum(success.values()) / len(success)
    assert mean >= MEAN_THRESHOLD, f"success per seed {success}, mean {mean:.2f}"
    succeeded = [seed for seed, rate in success.items() if rate > 0]
    assert len(succeeded) >= SEEDS_THAT_SUCCEED, f"success per seed {success}"
