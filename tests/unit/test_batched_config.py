"""``env.vectorize: batched`` at config validation: what each simulator allows, refused before
anything is built."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bidirpen_ray.config import ConfigError, load_config
from bidirpen_ray.runtime.bridge import build_algorithm_config, env_config_for
from bidirpen_ray.runtime.env_factory import BATCHED_KEY

NO_CUDA = not torch.cuda.is_available()


def test_several_sub_envs_on_the_cpu_simulator_name_the_gpu_backend_and_per_env() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(
            None,
            ["env.name=PickCube-v1", "env.vectorize=batched", "env.num_envs_per_env_runner=4"],
        )
    message = str(info.value)
    assert "env.sim_backend: gpu" in message
    assert "num_envs_per_env_runner" in message
    assert "per_env" in message


def test_batched_needs_a_maniskill_task() -> None:
    with pytest.raises(ConfigError, match=r"not a ManiSkill task: use env\.vectorize: per_env"):
        load_config(None, ["env.name=GridMaze-5x5-v0", "env.vectorize=batched"])


def test_one_cpu_sub_env_goes_through_rllibs_vector_entry_point() -> None:
    exp = load_config(
        None, ["env.name=PickCube-v1", "env.vectorize=batched", "env.num_envs_per_env_runner=1"]
    )
    assert env_config_for(exp)[BATCHED_KEY] is True
    assert env_config_for(exp, evaluation=True)[BATCHED_KEY] is False
    assert build_algorithm_config(exp).gym_env_vectorize_mode == "vector_entry_point"
    per_env = load_config(None, ["env.name=PickCube-v1"])
    assert build_algorithm_config(per_env).gym_env_vectorize_mode == "sync"


def test_an_unknown_vectorize_value_lists_the_allowed_ones() -> None:
    with pytest.raises(ConfigError, match=r"per_env.*batched"):
        load_config(None, ["env.vectorize=gpu"])


def test_cli_exits_2_before_training(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "bidirpen_ray.cli",
            "train",
            "--set",
            "env.name=PickCube-v1",
            "--set",
            "env.vectorize=batched",
            "--set",
            "env.num_envs_per_env_runner=8",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 2
    assert "env.sim_backend: gpu" in proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert not (tmp_path / "mlflow.db").exists()


def test_the_gpu_config_validates_without_a_gpu() -> None:
    """A cluster's GPU config is written and checked anywhere; CUDA is required where it runs."""
    path = Path(__file__).resolve().parents[2] / "tune_configs" / "pickcube_ppo_gpu.yaml"
    exp = load_config(path)
    assert (exp.env.sim_backend, exp.env.vectorize) == ("gpu", "batched")
    assert exp.algorithm.num_gpus_per_learner == 1


@pytest.mark.skipif(not NO_CUDA, reason="checks the refusal on a machine without CUDA")
@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        (["env.name=PickCube-v1", "env.sim_backend=gpu"], "env.sim_backend: gpu"),
        (
            ["env.name=PickCube-v1", "env.sim_backend=gpu", "env.vectorize=batched"],
            "env.sim_backend: gpu",
        ),
        (["algorithm.num_gpus_per_learner=1"], "algorithm.num_gpus_per_learner: 1"),
    ],
)
def test_a_gpu_run_without_cuda_exits_2_before_anything_is_built(
    tmp_path: Path, overrides: list[str], field: str
) -> None:
    sets = [arg for override in overrides for arg in ("--set", override)]
    proc = subprocess.run(
        [sys.executable, "-m", "bidirpen_ray.cli", "train", *sets],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr
    assert f"{field} needs CUDA" in proc.stderr
    assert "env.sim_backend: cpu" in proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert not (tmp_path / ".bidirpen").exists()  # no demos made, nothing trained


def test_a_gpu_learner_reserves_its_gpu_in_the_trials_own_bundle() -> None:
    """Where a Tune trial of the GPU simulator gets its GPU: Ray hides the card from a process
    that reserved none, and the local EnvRunner's simulator runs in the trial's process."""
    from bidirpen_ray.runtime.bridge import trial_resources

    exp = load_config(None, ["algorithm.num_gpus_per_learner=1"])
    assert trial_resources(exp).bundles[0] == {"CPU": 1.0, "GPU": 1.0}
    assert "GPU" not in trial_resources(load_config(None, [])).bundles[0]
