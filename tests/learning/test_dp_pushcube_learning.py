"""Plain Diffusion Policy learns PushCube-v1 from 20 motion-planning demos (issue #15's CI test).

The §VI.C reference row, trained on the demos alone (``algorithm.dp.self_imitation: false``):
three seeds of ``tune_configs/pushcube_dp.yaml`` at the CI sizes of :data:`CI_SETTINGS` (800
gradient steps at lr 1e-3, batch 64, 20 demos), each ending with the protocol's evaluation from
the task's ordinary initial states (:data:`EPISODES` episodes, the config's 100-step limit).

Threshold from measured runs (docs/benchmarks.md, "Issue 15: the DP learning test"), AMD EPYC
2-core, beside the full test suite: success 0.70 / 0.80 / 0.75 over 20 episodes for seeds 0-2
(mean 0.75); the same config with lr 1e-12 (a policy that never learns) scored 0.00. A seed
does not reproduce a run exactly (the window shuffle is Ray Data's unseeded local shuffle: a
seeded one repeats one order every epoch) nor across processor kinds, hence a mean threshold
with margin (0.40) and a lower floor per seed (0.15).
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
#: The sizes the threshold was measured with: 8 iterations x 100 gradient steps.
CI_SETTINGS = (
    "algorithm.dp.self_imitation=false",
    "algorithm.dp.num_demos=20",
    "algorithm.dp.batch_size=64",
    "algorithm.dp.lr=0.001",
    "stop.iterations=8",
)
#: The seeds' mean success must reach this, and every seed :data:`SEED_FLOOR`.
MEAN_THRESHOLD = 0.4
SEED_FLOOR = 0.15


@pytest.fixture(scope="module")
def pushcube_demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """20 PushCube demos by motion planning, converted to the config's pd_ee_delta_pos."""
    from bidirpen_ray.demos.motion_planning import generate_demos

    root = tmp_path_factory.mktemp("pushcube-dp-demos")
    generate_demos("PushCube-v1", 20, root, control_mode="pd_ee_delta_pos")
    return root


def _start(run_dir: Path, demo_dir: Path, seed: int) -> subprocess.Popen[str]:
    run_dir.mkdir(parents=True)
    overrides = [
        f"env.demo_dir={demo_dir}",
        f"evaluation.episodes={EPISODES}",
        "evaluation.interval_iterations=null",
        *CI_SETTINGS,
    ]
    return subprocess.Popen(
        [
            sys.executable, "-m", "bidirpen_ray.cli", "train",
            "--config", str(REPO / "tune_configs" / "pushcube_dp.yaml"),
            "--seed", str(seed),
            "--no-tracking",
            *(arg for item in overrides for arg in ("--set", item)),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=run_dir,
        # One torch thread per run: the runs share the 2 cores (docs/benchmarks.md, issue 15).
        env={**os.environ, "COLUMNS": "200", "OMP_NUM_THREADS": "1"},
    )  # fmt: skip


def _success_rate(out: str) -> float:
    match = re.search(r"success rate ([0-9.]+) over (\d+) evaluation episodes", out)
    assert match is not None, out[-3000:]
    assert int(match.group(2)) == EPISODES
    return float(match.group(1))


def test_plain_dp_learns_pushcube_from_twenty_demos(
    tmp_path: Path, pushcube_demo_dir: Path
) -> None:
    # All seeds at once: plain DP trains on the demos alone, so nothing in a run waits on
    # another's speed, and three one-thread runs keep both cores busy to the end.
    runs = {seed: _start(tmp_path / f"seed{seed}", pushcube_demo_dir, seed) for seed in SEEDS}
    success: dict[int, float] = {}
    for seed, proc in runs.items():
        out, _ = proc.communicate(timeout=1800)
        assert proc.returncode == 0, (seed, out[-3000:])
        success[seed] = _success_rate(out)

    mean = sum(success.values()) / len(success)
    assert mean >= MEAN_THRESHOLD, f"success per seed {success}, mean {mean:.2f}"
    # One lucky seed must not carry the others.
    low = {seed: rate for seed, rate in success.items() if rate < SEED_FLOOR}
    assert not low, f"seeds {low} below {SEED_FLOOR} (all: {success})"
