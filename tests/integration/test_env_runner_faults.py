"""An EnvRunner dies mid-sample (its process exits inside ``env.step``): RLlib recreates it,
training goes on, and the recreated runner holds the driver's curriculum state
(curriculum/callback.py, ``on_env_runners_recreated``). The crash is RLlib's ``CartPoleCrashing``
idea on our own env stack: ``runtime/env_factory.py``'s ``CrashOnceWrapper``, on for this test
only."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from bidirpen_ray.config import load_config
from bidirpen_ray.curriculum.callback import CurriculumCallback
from bidirpen_ray.curriculum.reset_wrapper import REVERSE
from bidirpen_ray.runtime.bridge import build_algorithm_config
from bidirpen_ray.runtime.demos import prepare_demos
from bidirpen_ray.runtime.env_factory import CRASH_AFTER_STEPS, CRASH_ONCE_KEY

SETTINGS = [
    "env.name=GridMaze-5x5-v0",
    "env.num_envs_per_env_runner=2",
    "algorithm.name=ppo",
    "algorithm.hidden_sizes=[16, 16]",
    "algorithm.train_batch_size=128",
    "algorithm.minibatch_size=64",
    "algorithm.num_epochs=1",
    "algorithm.num_env_runners=1",
    "algorithm.env_runner_restart_delay_s=0",
    "penalty.enabled=true",
    "curriculum.bidirectional=true",
    "tracking.enabled=false",
]


@pytest.mark.usefixtures("ray_local")
def test_env_runner_dying_mid_sample_is_recreated_with_the_curriculum_state(
    tmp_path: Path,
) -> None:
    exp = load_config(None, SETTINGS)
    prepare_demos(exp)
    config = build_algorithm_config(exp)
    config.env_config[CRASH_ONCE_KEY] = str(tmp_path)
    algo = config.build_algo()
    try:
        group = algo.env_runner_group
        sampled_after_restart: list[int] = []
        deadline = time.monotonic() + 240
        # 64 steps per sub-env per iteration: the crash comes in iteration 3. Iterations without
        # a healthy runner sample nothing and return at once while Ray restarts the actor.
        while len(sampled_after_restart) < 3 and time.monotonic() < deadline:
            steps = int(algo.train()["num_env_steps_sampled_lifetime"])
            if group.num_remote_worker_restarts() >= 1:
                sampled_after_restart.append(steps)
        assert (tmp_path / "crashed").exists(), "no env got to the crash step"
        assert group.num_remote_worker_restarts() == 1
        assert group.num_healthy_remote_env_runners() == 1
        assert len(sampled_after_restart) == 3, "the runner was not recreated in time"
        # Training went on: the recreated runner samples every iteration.
        assert sampled_after_restart[0] < sampled_after_restart[1] < sampled_after_restart[2]
        assert sampled_after_restart[0] > CRASH_AFTER_STEPS
        callback = next(c for c in algo.callbacks if isinstance(c, CurriculumCallback))  # type: ignore[attr-defined]
        assert callback.reverse is not None
        # Each runner keeps its own rng; the rest is the driver's (pointers, streaks, solved).
        master = {k: v for k, v in callback.reverse.state_dict().items() if k != "rng_state"}
        (states,) = group.foreach_env_runner(
            # A lambda, pickled by value: the workers cannot import this test module.
            lambda runner: list(runner.env.unwrapped.call("curriculum_state")),
            local_env_runner=False,
        )
        assert len(states) == 2, "the recreated runner has no curriculum wrapper"
        for state in states:  # every sub-env of the new runner
            own = {k: v for k, v in state[REVERSE].items() if k != "rng_state"}
            assert own == master, (own, master)
        # Not the initial state (every t_i at its demo's end, no streaks): something to compare.
        assert master["start_pointers"] != master["demo_lengths"] or any(master["streaks"])
    finally:
        algo.stop()
