"""`bidirpen train` on PickCube-v1 with the reverse curriculum: demos made on first use, t_i moves.

The ManiSkill3 curriculum acceptance run, shortened: the CLI generates the demos into its cache,
trains PPO (penalty + bidirectional) for a few thousand steps and records the curriculum in MLflow.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from mlflow.tracking import MlflowClient

REPO = Path(__file__).resolve().parents[2]
POINTER = "env_runners/curriculum/reverse/mean_relative_pointer"


def test_train_on_pickcube_moves_the_reverse_frontier(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    settings = [
        "env.demo_dir=demos",
        "env.num_demos=3",
        "evaluation.episodes=3",
        "algorithm.train_batch_size=1000",
        "algorithm.minibatch_size=250",
        "algorithm.num_epochs=2",
        "algorithm.hidden_sizes=[64, 64]",
    ]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "bidirpen_ray.cli",
            "train",
            "--config",
            str(REPO / "tune_configs" / "pickcube.yaml"),
            "--env-steps",
            "4000",
            "--tracking-uri",
            uri,
            *[arg for item in settings for arg in ("--set", item)],
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=tmp_path,
        env={**os.environ, "COLUMNS": "200"},  # one line per table row
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "mean t_i/T_i" in proc.stdout
    cached = tmp_path / "demos" / "PickCube-v1" / "motionplanning"
    assert (cached / "trajectory.h5").exists()
    assert (cached / "trajectory.state.pd_joint_delta_pos.physx_cpu.h5").exists()

    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("bidirpen")
    assert experiment is not None
    (run,) = client.search_runs([experiment.experiment_id])
    logged = client.get_metric_history(run.info.run_id, POINTER)
    history = [m.value for m in sorted(logged, key=lambda m: (m.step, m.timestamp))]
    assert len(history) >= 4
    # RFCL start pointers only move back (t_i ← max(t_i − δ, 0)): mean t_i/T_i never rises.
    assert history == sorted(history, reverse=True), history
    # At least one start pointer moved back from its demo's end: mean t_i / T_i fell below 1.
    assert min(history) < 1.0, history
    reverse_success = client.get_metric_history(run.info.run_id, "env_runners/success_rate_reverse")
    assert reverse_success, "reverse episodes were played and scored"
