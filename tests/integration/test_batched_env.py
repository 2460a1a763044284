"""The batched ManiSkill env through RLlib, on real CPU simulators.

RLlib's EnvRunner samples the same seeds and random actions from (a) its own vector of single
envs (``env.vectorize: per_env``: gymnasium's NEXT_STEP ``SyncVectorEnv``) and (b) the batched
NEXT_STEP adapter, over gymnasium's SAME_STEP ``SyncVectorEnv`` of CPU envs (the stand-in for
ManiSkill's GPU vector env) and over one ManiSkill simulator through ``ManiSkillVectorEnv`` (the
GPU path's own code, with the one sub-env the CPU simulator allows). The episodes RLlib records
must be identical step for step, across many resets, reverse and forward: observations, actions,
rewards (penalty-shaped), terminated / truncated, and the infos the penalty reads.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.tune.registry import register_env

from bidirpen_ray import info_keys
from bidirpen_ray.config import load_config
from bidirpen_ray.envs.batched import SyncVectorSource
from bidirpen_ray.envs.maniskill import ManiSkillEnv
from bidirpen_ray.runtime.batched_env import BatchedManiSkillEnv
from bidirpen_ray.runtime.bridge import build_algorithm_config
from bidirpen_ray.training import TrainingRun

#: Short episodes, so a few hundred steps hold many resets of both directions.
EPISODE_STEPS = 12
SYNC_SOURCE_ENV = "bidirpen-test-batched-sync"

#: The infos the penalty and the curriculum read (info_keys), compared at every step.
PENALTY_INFOS = (
    info_keys.POSITION,
    info_keys.REFERENCE,
    info_keys.REFERENCE_ACTION,
    info_keys.ELAPSED_STEPS,
    info_keys.IS_REVERSE,
    info_keys.SUCCESS,
    info_keys.DEMO_ID,
    info_keys.START_INDEX,
    info_keys.RESET_SEED,
    info_keys.RAW_REWARD,
    info_keys.STEP_PENALTY,
)


def _overrides(demos: Path, num_envs: int, vectorize: str) -> list[str]:
    return [
        "env.name=PickCube-v1",
        f"env.demos={demos}",
        f"env.max_episode_steps={EPISODE_STEPS}",
        f"env.num_envs_per_env_runner={num_envs}",
        f"env.vectorize={vectorize}",
        "algorithm.name=sac",
        "algorithm.num_env_runners=0",
        "penalty.enabled=true",
        "curriculum.bidirectional=true",
        "curriculum.forward_fraction=0.5",
        "curriculum.forward.num_seeds=20",
    ]


def _sync_source_env(env_config: Mapping[str, Any]) -> BatchedManiSkillEnv:
    """The adapter over gymnasium's SAME_STEP SyncVectorEnv of CPU envs (vector entry point)."""
    kwargs = {"task_id": "PickCube-v1", **dict(env_config["env_kwargs"])}
    source = SyncVectorSource(lambda: ManiSkillEnv(**kwargs), int(env_config["num_envs"]))
    return BatchedManiSkillEnv(
        source, curriculum=env_config["curriculum"], penalty=env_config["penalty"]
    )


def _runner(demos: Path, num_envs: int, path: str) -> SingleAgentEnvRunner:
    # The CPU simulator takes one sub-env per ManiSkill env: the SyncVectorEnv stand-in is
    # wired here, in the test, under a per-env config (which the schema allows).
    vectorize = "batched" if path == "maniskill_source" else "per_env"
    exp = load_config(None, _overrides(demos, num_envs, vectorize))
    config = build_algorithm_config(exp)
    if path == "sync_source":
        register_env(SYNC_SOURCE_ENV, _sync_source_env)
        config.environment(SYNC_SOURCE_ENV)
        config.env_runners(gym_env_vectorize_mode="vector_entry_point")
    runner = SingleAgentEnvRunner(config=config)
    runner.env.action_space.seed(11)  # the same random actions on both paths
    return runner


def _assert_same_infos(expected: list[dict[str, Any]], actual: list[dict[str, Any]]) -> None:
    assert len(expected) == len(actual)
    for t, (want, got) in enumerate(zip(expected, actual, strict=True)):
        for key in PENALTY_INFOS:
            assert (key in want) == (key in got), (t, key)
            if key in want:
                np.testing.assert_array_equal(
                    np.asarray(got[key]), np.asarray(want[key]), err_msg=f"{key} at {t}"
                )


@pytest.mark.parametrize(("path", "num_envs"), [("sync_source", 3), ("maniskill_source", 1)])
def test_rllib_records_the_per_env_episodes_step_for_step(
    pickcube_demos: Path, path: str, num_envs: int
) -> None:
    reference = _runner(pickcube_demos, num_envs, "per_env")
    batched = _runner(pickcube_demos, num_envs, path)
    assert type(batched.env.unwrapped).__name__ == "BatchedManiSkillEnv"
    try:
        for _ in range(2):  # across sample() calls: episodes carried over in both
            want = reference.sample(num_timesteps=40 * num_envs, random_actions=True)
            got = batched.sample(num_timesteps=40 * num_envs, random_actions=True)
            assert [len(e) for e in got] == [len(e) for e in want]
            directions = set()
            for a, b in zip(want, got, strict=True):
                np.testing.assert_array_equal(b.get_observations(), a.get_observations())
                np.testing.assert_array_equal(b.get_actions(), a.get_actions())
                np.testing.assert_array_equal(b.get_rewards(), a.get_rewards())
                assert (b.is_terminated, b.is_truncated) == (a.is_terminated, a.is_truncated)
                _assert_same_infos(a.get_infos(), b.get_infos())
                directions.add(bool(a.get_infos()[0][info_keys.IS_REVERSE]))
        # Many resets, of both directions, and the penalty shaped the rewards.
        assert directions == {True, False}
        done = [e for e in want if e.is_done]
        assert len(done) >= 3 * num_envs - 1
        assert any(info[info_keys.STEP_PENALTY] > 0 for e in got for info in e.get_infos()[1:])
        # The curriculum outcomes the driver collects, sub-env by sub-env.
        outcomes_want = reference.env.unwrapped.call("pop_curriculum_outcomes")
        outcomes_got = batched.env.unwrapped.call("pop_curriculum_outcomes")
        assert outcomes_got == outcomes_want
    finally:
        reference.stop()
        batched.stop()


def test_a_batched_run_trains_and_the_curriculum_callback_reaches_its_sub_envs(
    ray_local: None, pickcube_demos: Path
) -> None:
    exp = load_config(
        None,
        [
            *_overrides(pickcube_demos, 1, "batched"),
            "algorithm.sac.learning_starts=32",
            "algorithm.sac.train_batch_size=32",
            "algorithm.hidden_sizes=[32]",
            "stop.iterations=2",
        ],
    )
    run = TrainingRun(exp)
    algo = run.build()
    try:
        result = algo.train()
        result = algo.train()
    finally:
        algo.stop()
    runners = result["env_runners"]
    assert runners["curriculum/episodes_recorded"] > 0
    assert runners["num_env_steps_sampled_lifetime"] > 0
