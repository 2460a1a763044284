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

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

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


def _start(run_dir: Path, seed: int) -> subprocess.Popen[str]:
    run_dir.mkdir(parents=True)
    overrides = [f"evaluation.episodes={EPISODES}", *CI_SETTINGS]
    return subprocess.Popen(
        [
            sys.executable, "-m", "bidirpen_ray.cli", "train",
            "--config", str(REPO / "tune_configs" / "pushcube_tdmpc2.yaml"),
            "--variant", "baseline",
            "--seed", str(seed),
            "--no-tracking",
            *(arg for item in overrides for arg in ("--set", item)),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=run_dir,
        # One torch thread per run: the three runs share the 2 cores.
        env={**os.environ, "COLUMNS": "200", "OMP_NUM_THREADS": "1"},
    )  # fmt: skip


def _success_rate(out: str) -> float:
    match = re.search(r"success rate ([0-9.]+) over (\d+) evaluation episodes", out)
    assert match is not None, out[-3000:]
    assert int(match.group(2)) == EPISODES
    return float(match.group(1))


def test_tdmpc2_learns_to_push_the_cube_over_seeds(tmp_path: Path) -> None:
    # All seeds at once: a run's env-step budget does not depend on its speed.
    runs = {seed: _start(tmp_path / f"seed{seed}", seed) for seed in SEEDS}
    success: dict[int, float] = {}
    for seed, proc in runs.items():
        out, _ = proc.communicate(timeout=2400)
        assert proc.returncode == 0, (seed, out[-3000:])
        success[seed] = _success_rate(out)

    mean = sum(success.values()) / len(success)
    assert mean >= MEAN_THRESHOLD, f"success per seed {success}, mean {mean:.2f}"
    succeeded = [seed for seed, rate in success.items() if rate > 0]
    assert len(succeeded) >= SEEDS_THAT_SUCCEED, f"success per seed {success}"
