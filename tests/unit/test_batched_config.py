"""``env.vectorize: batched`` at config validation: what each simulator allows, refused before
anything is built (#17, item 5)."""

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
    with pytest.raises(ConfigError, match="not a ManiSkill task: use env.vectorize: per_env"):
        load_config(None, ["env.name=GridMaze-5x5-v0", "env.vectorize=batched"])


@pytest.mark.skipif(not NO_CUDA, reason="checks the refusal on a machine without CUDA")
@pytest.mark.parametrize("vectorize", ["batched", "per_env"])
def test_gpu_backend_without_cuda_is_refused(vectorize: str) -> None:
    with pytest.raises(ConfigError, match=r"needs CUDA \(torch.cuda.is_available\(\) is False"):
        load_config(
            None,
            ["env.name=PickCube-v1", "env.sim_backend=gpu", f"env.vectorize={vectorize}"],
        )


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
    with pytest.raises(ConfigError, match="per_env.*batched"):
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
