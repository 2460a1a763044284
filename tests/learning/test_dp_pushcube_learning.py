"""Plain Diffusion Policy learns PushCube-v1 from 20 motion-planning demos (the DP CI test).

The §VI.C reference row, trained on the demos alone (``algorithm.dp.self_imitation: false``):
three seeds of ``tune_configs/pushcube_dp.yaml`` at the CI sizes of :data:`CI_SETTINGS` (800
gradient steps at lr 1e-3, batch 64, 20 demos), each ending with the protocol's evaluation from
the task's ordinary initial states (:data:`EPISODES` episodes, the config's 100-step limit).

Threshold from measured runs (docs/experiments/2026-12-16-learning-test-thresholds.md,
"Diffusion Policy PushCube learning test"), AMD EPYC 2-core, beside the full test suite: success
0.70 / 0.80 / 0.75 over 20 episodes for seeds 0-2 (mean 0.75); the same config with lr 1e-12 (a
policy that never learns) scored 0.00. A seed does not reproduce a run exactly (the window shuffle
is Ray Data's unseeded local shuffle: a seeded one repeats one order every epoch) nor across
processor kinds, hence a mean threshold with margin (0.40) and a lower floor per seed (0.15).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from support import train_success_over_seeds

pytestmark = pytest.mark.learning

REPO = Path(__file__).resolve().parents[2]
SEEDS = (0, 1, 2)
EPISODES = 20
#: The sizes the threshold was measured with: 8 iterations x 100 gradient steps.
CI_SETTINGS = (
    "algorithm.dp.self_imitation=false",
    "env.num_demos=20",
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


def test_plain_dp_learns_pushcube_from_twenty_demos(
    tmp_path: Path, pushcube_demo_dir: Path
) -> None:
    # All seeds at once: plain DP trains on the demos alone, so nothing in a run waits on
    # another's speed, and three one-thread runs keep both cores busy to the end.
    results = train_success_over_seeds(
        REPO / "tune_configs" / "pushcube_dp.yaml",
        [
            f"env.demo_dir={pushcube_demo_dir}",
            f"evaluation.episodes={EPISODES}",
            "evaluation.interval_iterations=null",
            *CI_SETTINGS,
        ],
        seeds=SEEDS,
        episodes=EPISODES,
        root=tmp_path,
        timeout=1800,
    )
    success = {seed: result.success for seed, result in results.items()}

    mean = sum(success.values()) / len(success)
    assert mean >= MEAN_THRESHOLD, f"success per seed {success}, mean {mean:.2f}"
    # One lucky seed must not carry the others.
    low = {seed: rate for seed, rate in success.items() if rate < SEED_FLOOR}
    assert not low, f"seeds {low} below {SEED_FLOOR} (all: {success})"
