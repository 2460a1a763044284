"""BidirRLPD learns on PushCube-v1 from 5 motion-planning demos (the RLPD study's CI learning test).

What is learned in a CI budget is the reverse curriculum (§III.C, RFCL): a start pointer t_i moves
back only after ``success_streak`` successes in a row from it, so how far the frontier gets is how
far back along the demos the policy solves the task. Random pushes get it some way too (a reverse
start restores the cube's velocity, and the last steps of a push finish by themselves), so the
test trains three seeds of ``tune_configs/pushcube_rlpd.yaml`` (with the controller and sizes it
was measured with, :data:`MEASURED_WITH`) side by side with a control run of
the same config that never updates (``learning_starts`` beyond the budget), and asserts that the
seeds' mean frontier ends ``MARGIN`` behind the control's and that every seed ends behind it.

Threshold and budget from measured runs (docs/experiments/2026-12-16-learning-test-thresholds.md,
"RLPD PushCube learning test"), 6k steps, Intel Xeon 2-core: the shipped config gave 0.610 / 0.655 /
0.668 (mean 0.644), the same without distillation 0.655 / 0.655 / 0.691 (mean 0.667), the control
0.725 in both runs (0.713-0.725 over seeds 0-2 at 8k). Seeds reproduce exactly on one machine but
not across processor kinds, hence the margin on the mean (0.081 and 0.058 measured against 0.04
required).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

pytestmark = pytest.mark.learning

REPO = Path(__file__).resolve().parents[2]
POINTER = "env_runners/curriculum/reverse/mean_relative_pointer"
SEEDS = (0, 1, 2)
#: Env steps per run.
ENV_STEPS = 6000
#: How far (in t_i / T_i) the trained seeds' mean must end behind the never-updated control.
MARGIN = 0.04
#: The controller and sizes the threshold was measured with (the config has since moved to the
#: end-effector controller, UTD 1 and [256]x2; this test was not re-measured with those).
MEASURED_WITH = (
    "env.control_mode=pd_joint_delta_pos",
    "algorithm.rlpd.utd_ratio=0.5",
    "algorithm.hidden_sizes=[256,256,256]",
)


@pytest.fixture(scope="module")
def pushcube_demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The config's 5 PushCube demos, made by motion planning in the test run."""
    from bidirpen_ray.demos.motion_planning import generate_demos

    root = tmp_path_factory.mktemp("pushcube-demos")
    generate_demos("PushCube-v1", 5, root, control_mode="pd_joint_delta_pos")
    return root


def _start(run_dir: Path, demo_dir: Path, seed: int, *settings: str) -> subprocess.Popen[str]:
    run_dir.mkdir(parents=True)
    overrides = [
        f"env.demo_dir={demo_dir}",
        "evaluation.episodes=2",
        "evaluation.interval_env_steps=null",
        *MEASURED_WITH,
        *settings,
    ]
    return subprocess.Popen(
        [
            sys.executable, "-m", "bidirpen_ray.cli", "train",
            "--config", str(REPO / "tune_configs" / "pushcube_rlpd.yaml"),
            "--seed", str(seed),
            "--env-steps", str(ENV_STEPS),
            "--tracking-uri", f"sqlite:///{run_dir / 'mlflow.db'}",
            *(arg for item in overrides for arg in ("--set", item)),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=run_dir,
        env={**os.environ, "COLUMNS": "200"},
    )  # fmt: skip


def _final_pointer(run_dir: Path) -> float:
    client = MlflowClient(tracking_uri=f"sqlite:///{run_dir / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("bidirpen")
    assert experiment is not None
    (run,) = client.search_runs([experiment.experiment_id])
    history = client.get_metric_history(run.info.run_id, POINTER)
    assert history, f"{POINTER} was not logged"
    return float(max(history, key=lambda m: (m.step, m.timestamp)).value)


def test_rlpd_moves_the_pushcube_frontier_past_a_policy_that_never_learns(
    tmp_path: Path, pushcube_demo_dir: Path
) -> None:
    runs = {
        f"seed{seed}": _start(tmp_path / f"seed{seed}", pushcube_demo_dir, seed) for seed in SEEDS
    }
    runs["control"] = _start(
        tmp_path / "control", pushcube_demo_dir, 0, "algorithm.sac.learning_starts=100000000"
    )
    for name, proc in runs.items():
        out, _ = proc.communicate(timeout=2400)
        assert proc.returncode == 0, (name, out[-3000:])

    control = _final_pointer(tmp_path / "control")
    trained = {seed: _final_pointer(tmp_path / f"seed{seed}") for seed in SEEDS}
    mean = sum(trained.values()) / len(trained)
    assert mean <= control - MARGIN, (
        f"trained frontiers {trained} (mean {mean:.3f}) are not {MARGIN} behind the "
        f"never-updated control's {control:.3f}"
    )
    # And every seed is ahead of the control: one lucky seed must not carry the others.
    not_ahead = {seed: pointer for seed, pointer in trained.items() if pointer >= control}
    assert not not_ahead, f"seeds {not_ahead} ended no further back than the control {control:.3f}"
