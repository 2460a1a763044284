"""The lean sampling path records the same episodes as RLlib's default pipelines.

For each case two algorithms are built from one experiment that differs only in
``algorithm.sampling_connectors`` (``rllib`` / ``lean``), each seeded the same way, and their
local EnvRunners sample the same number of steps, exploring and then not. The episodes must be
identical: observations, actions (the module's, before unsquashing), rewards, flags, every
extra model output (log-probabilities, distribution inputs) and the infos the penalty reads.
Real simulators on local Ray: the grid maze (Discrete actions, PPO) and ManiSkill's PickCube-v1
(Box actions: PPO's Gaussian, unsquashed; SAC's tanh-squashed Gaussian).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ray.rllib.algorithms.algorithm import Algorithm

from bidirpen_ray import info_keys
from bidirpen_ray.config import ExperimentConfig, load_config
from bidirpen_ray.connectors.lean_env_to_module import LatestObservationsToTensor
from bidirpen_ray.connectors.lean_module_to_env import SampleActionsForVectorEnv
from bidirpen_ray.runtime.bridge import build_algorithm_config
from bidirpen_ray.runtime.demos import prepare_demos

pytestmark = pytest.mark.usefixtures("ray_local")

COMMON = [
    "algorithm.num_env_runners=0",
    "algorithm.hidden_sizes=[32, 32]",
    "penalty.enabled=true",
    "curriculum.bidirectional=true",
    "tracking.enabled=false",
    "seed=7",
]
INFO_KEYS_COMPARED = (
    info_keys.POSITION,
    info_keys.SUCCESS,
    info_keys.IS_REVERSE,
    info_keys.DEMO_ID,
    info_keys.START_INDEX,
    info_keys.RAW_REWARD,
)


def experiment(overrides: list[str], sampling: str) -> ExperimentConfig:
    exp = load_config(None, [*COMMON, *overrides, f"algorithm.sampling_connectors={sampling}"])
    prepare_demos(exp)
    return exp


def sampled(exp: ExperimentConfig, steps: int) -> list[list[Any]]:
    """Episodes of ``steps`` exploring and then ``steps`` greedy env steps (fresh episodes: an
    episode must not mix the two, its extra model outputs differ) of a fresh algorithm."""
    algo: Algorithm = build_algorithm_config(exp).build_algo()
    try:
        runner = algo.env_runner
        explored = runner.sample(num_timesteps=steps, explore=True, random_actions=False)
        greedy = runner.sample(
            num_timesteps=steps, explore=False, random_actions=False, force_reset=True
        )
        pieces = [type(c) for c in runner._env_to_module.connectors] + [
            type(c) for c in runner._module_to_env.connectors
        ]
        lean = [LatestObservationsToTensor, SampleActionsForVectorEnv]
        assert (pieces == lean) == (exp.algorithm.sampling_connectors == "lean"), pieces
        return [explored, greedy]
    finally:
        algo.stop()


def assert_same_info(a: Any, b: Any, where: str) -> None:
    for key in INFO_KEYS_COMPARED:
        if key in a or key in b:
            np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=where)


def assert_same_episodes(rllib: list[Any], lean: list[Any]) -> None:
    assert len(rllib) == len(lean)
    for i, (a, b) in enumerate(zip(rllib, lean, strict=True)):
        where = f"episode chunk {i}"
        assert len(a) == len(b) > 0, where
        assert (a.is_terminated, a.is_truncated) == (b.is_terminated, b.is_truncated), where
        np.testing.assert_array_equal(a.get_observations(), b.get_observations(), where)
        np.testing.assert_array_equal(a.get_actions(), b.get_actions(), where)
        np.testing.assert_array_equal(a.get_rewards(), b.get_rewards(), where)
        assert sorted(a.extra_model_outputs) == sorted(b.extra_model_outputs), where
        for key in a.extra_model_outputs:
            left, right = a.get_extra_model_outputs(key), b.get_extra_model_outputs(key)
            assert np.asarray(left).dtype == np.asarray(right).dtype, (where, key)
            np.testing.assert_array_equal(left, right, f"{where}: {key}")
        for t, (info_a, info_b) in enumerate(zip(a.get_infos(), b.get_infos(), strict=True)):
            assert_same_info(info_a, info_b, f"{where}, step {t}")


@pytest.mark.parametrize(
    ("overrides", "steps"),
    [
        pytest.param(
            ["env.name=GridMaze-8x8-v0", "env.num_envs_per_env_runner=4", "algorithm.name=ppo"],
            400,
            id="grid-ppo-discrete",
        ),
        pytest.param(
            ["env.name=PickCube-v1", "env.num_envs_per_env_runner=2", "algorithm.name=ppo"],
            120,
            id="pickcube-ppo-gaussian",
        ),
        pytest.param(
            ["env.name=PickCube-v1", "env.num_envs_per_env_runner=2", "algorithm.name=sac"],
            120,
            id="pickcube-sac-squashed",
        ),
    ],
)
def test_lean_path_records_the_episodes_of_rllibs_default_pipelines(
    overrides: list[str], steps: int, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    if "env.name=PickCube-v1" in overrides:
        demos = request.getfixturevalue("pickcube_demos")
        overrides = [*overrides, f"env.demos={demos}"]
    else:
        overrides = [*overrides, f"env.demo_dir={tmp_path}"]
    rllib = sampled(experiment(overrides, "rllib"), steps)
    lean = sampled(experiment(overrides, "lean"), steps)
    for mode, (a, b) in zip(("explore", "greedy"), zip(rllib, lean, strict=True), strict=True):
        assert sum(len(e) for e in a) >= steps, mode
        assert_same_episodes(a, b)
