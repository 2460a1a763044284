"""Curriculum resets on the real ManiSkill CPU simulator, and the RLlib callback (§III.C)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bidirpen_ray.config import load_config
from bidirpen_ray.config.specs import curriculum_spec_for
from bidirpen_ray.curriculum.callback import CurriculumCallback
from bidirpen_ray.curriculum.reset_wrapper import CurriculumResetWrapper, build_curricula
from bidirpen_ray.envs.maniskill import ManiSkillEnv
from bidirpen_ray.specs import CurriculumSpec

PICKCUBE_IS_GRASPED = 18  # contact-derived, stale right after a restore (see test_maniskill_demos)


def _settings(demos: Path, forward_fraction: float) -> CurriculumSpec:
    exp = load_config(
        None,
        [
            "env.name=PickCube-v1",
            f"env.demos={demos}",
            "curriculum.bidirectional=true",
            f"curriculum.forward_fraction={forward_fraction}",
            "curriculum.forward.num_seeds=50",
        ],
    )
    return curriculum_spec_for(exp)


@pytest.fixture(scope="module")
def reverse_env(pickcube_demos: Path) -> Any:
    env = CurriculumResetWrapper(ManiSkillEnv("PickCube-v1"), _settings(pickcube_demos, 0.0))
    yield env
    env.close()


def test_reverse_reset_restores_the_frontier_demo_state(reverse_env: Any) -> None:
    others = np.arange(42) != PICKCUBE_IS_GRASPED
    for _ in range(6):
        obs, info = reverse_env.reset()
        demo = reverse_env.demos.trajectories[info["demo_id"]]
        k = info["start_index"]
        assert info["is_reverse"] is True
        assert info["reset_seed"] == demo.seed
        # Fresh curriculum: every t_i is at the demo's end, so every start is T_i.
        assert k == demo.length
        np.testing.assert_allclose(obs[others], demo.obs[k][others], atol=1e-5)
        reference = np.asarray(info["reference"])
        assert reference.shape == (demo.length - k + 1, 6)
        np.testing.assert_allclose(reference[0], info["position"], atol=1e-6)


def test_moved_pointers_reach_the_env_and_shorten_nothing_below_zero(
    reverse_env: Any, pickcube_demos: Path
) -> None:
    driver_reverse, _driver_forward = build_curricula(
        _settings(pickcube_demos, 0.0), reverse_env.references.demo_lengths
    )
    # Scripted successes at the frontier of demo 0: 3 successes move t_0 back by δ = 1, so
    # 3 * (T_0 + 2) successes take it to 0 and solve it, never below.
    T0 = driver_reverse.demo_lengths[0]
    for _ in range(3 * (T0 + 2)):
        driver_reverse.record(0, driver_reverse.start_pointers[0], True)
    assert driver_reverse.start_pointers[0] == 0
    assert driver_reverse.solved[0]
    for _ in range(6):
        driver_reverse.record(1, driver_reverse.start_pointers[1], True)
    t1 = driver_reverse.start_pointers[1]
    assert t1 == driver_reverse.demo_lengths[1] - 2
    reverse_env.load_curriculum_state({"reverse": driver_reverse.state_dict()})
    assert reverse_env.reverse.start_pointers == driver_reverse.start_pointers
    starts: dict[int, set[int]] = {}
    for _ in range(40):
        _, info = reverse_env.reset()
        starts.setdefault(info["demo_id"], set()).add(info["start_index"])
    # Solved demo 0 is no longer sampled while unsolved ones remain; demo 1 starts at t_1 + k.
    assert 0 not in starts
    assert starts[1] <= set(range(t1, driver_reverse.demo_lengths[1] + 1))


def test_reverse_episodes_get_rfcl_time_limits(reverse_env: Any) -> None:
    rng = np.random.default_rng(0)
    _, info = reverse_env.reset()
    demo = reverse_env.demos.trajectories[info["demo_id"]]
    limit = 16 + (demo.length - info["start_index"]) // 3
    steps, done = 0, False
    terminated = truncated = False
    while not done:
        _, _, terminated, truncated, step_info = reverse_env.step(rng.uniform(-1, 1, 8))
        steps += 1
        done = terminated or truncated
        assert step_info["is_reverse"]
        assert step_info["demo_id"] == info["demo_id"]
    # It ends by termination (success or failure) within the limit, or is truncated exactly at it.
    assert (terminated and steps <= limit) or (truncated and steps == limit), (steps, limit)
    outcomes = reverse_env.pop_curriculum_outcomes()
    assert outcomes[-1]["direction"] == "reverse"
    assert outcomes[-1]["start_index"] == info["start_index"]
    assert reverse_env.pop_curriculum_outcomes() == []


def test_forward_resets_replay_seeds_with_their_references(pickcube_demos: Path) -> None:
    env = CurriculumResetWrapper(ManiSkillEnv("PickCube-v1"), _settings(pickcube_demos, 1.0))
    try:
        demo_seeds = {t.seed: i for i, t in enumerate(env.demos.trajectories)}
        seen = set()
        for _ in range(60):
            _, info = env.reset()
            assert info["is_reverse"] is False
            assert info["start_index"] == 0
            seed = info["reset_seed"]
            assert 0 <= seed < 50
            seen.add(seed)
            if seed in demo_seeds:
                assert info["demo_id"] == demo_seeds[seed]
                np.testing.assert_allclose(
                    np.asarray(info["reference"]), env.references[demo_seeds[seed]].states
                )
            # The wrapper's a*_t comes from the demo in the same controller.
            assert info["reference_action"].shape == (8,)
        # Without recorded outcomes every seed is unseen, so PLR samples uniformly over the
        # pool: ~35 distinct of 50 expected in 60 draws.
        assert len(seen) > 25
        # The reference check above ran: some draws were seeds the demos were recorded from.
        assert seen & demo_seeds.keys(), (sorted(seen), sorted(demo_seeds))
    finally:
        env.close()


def test_ppo_on_pickcube_samples_both_directions_and_advances_the_curriculum(
    ray_local: None, pickcube_demos: Path
) -> None:
    from bidirpen_ray.runtime.bridge import build_algorithm_config

    exp = load_config(
        None,
        [
            "env.name=PickCube-v1",
            f"env.demos={pickcube_demos}",
            "env.num_envs_per_env_runner=2",
            "penalty.enabled=true",
            "curriculum.bidirectional=true",
            "curriculum.forward_fraction=0.5",
            "algorithm.train_batch_size=400",
            "algorithm.minibatch_size=200",
            "algorithm.num_epochs=1",
            "algorithm.hidden_sizes=[32, 32]",
            "algorithm.initial_log_std=-1.6",
        ],
    )
    algo = build_algorithm_config(exp).build_algo()
    try:
        episodes = algo.env_runner.sample(num_timesteps=500)
        done = [ep for ep in episodes if ep.is_done]
        directions = set()
        for ep in done:
            infos = ep.get_infos()
            tags = {(i["is_reverse"], i["demo_id"], i["start_index"]) for i in infos}
            assert len(tags) == 1, "every step of an episode carries the same tags"
            is_reverse, demo_id, start = tags.pop()
            directions.add(is_reverse)
            if is_reverse:
                T = algo.env_runner.env.unwrapped.call("demos")[0].trajectories[demo_id].length
                assert len(ep) <= 16 + (T - start) // 3
            else:
                assert start == 0
        assert directions == {True, False}

        result = algo.train()
        runners = result["env_runners"]
        assert runners["curriculum/episodes_recorded"] > 0
        assert 0.0 < runners["reverse_episode_fraction"] < 1.0
        # The connector logged P_total of the PickCube episodes (no module: learners/...). An
        # untrained policy's states are never exactly the demo's: both are strictly positive.
        assert result["learners"]["penalty/total"] > 0.0
        assert result["learners"]["penalty/dev_reverse"] > 0.0

        # The driver's state reaches every sub-env after each iteration.
        callback = next(c for c in algo.callbacks if isinstance(c, CurriculumCallback))
        assert callback.reverse is not None
        # The logged mean t_i / T_i is the driver's curriculum after this (first) iteration:
        # below 1 exactly when a start pointer moved back from its demo's end in it.
        reverse = callback.reverse
        relative = np.mean(
            [t / T for t, T in zip(reverse.start_pointers, reverse.demo_lengths, strict=True)]
        )
        logged = runners["curriculum/reverse/mean_relative_pointer"]
        assert logged == pytest.approx(relative)
        assert (logged < 1.0) is (runners["curriculum/reverse/pointer_moves"] > 0)
        env_states = algo.env_runner.env.unwrapped.call("curriculum_state")
        for state in env_states:
            assert state["reverse"]["start_pointers"] == list(callback.reverse.start_pointers)
            assert (
                state["forward"]["episode_count"] == callback.forward.state_dict()["episode_count"]
            )
    finally:
        algo.stop()


def test_rlpd_on_pickcube_trains_on_demo_and_online_rows_of_both_directions(
    ray_local: None, pickcube_demos: Path
) -> None:
    """Continuous BidirRLPD from a motion-planning demo file: the offline table holds the demos
    (sparse rewards, shaped by the penalty), both directions reach the online table, and one
    ``train()`` takes ``utd_ratio`` gradient steps per sampled env step on half-demo batches."""
    from ray.rllib.core.columns import Columns

    from bidirpen_ray.connectors.add_info_column_to_batch import IS_DEMO, IS_REVERSE
    from bidirpen_ray.runtime.bridge import build_algorithm_config

    exp = load_config(
        None,
        [
            "env.name=PickCube-v1",
            f"env.demos={pickcube_demos}",
            "env.num_envs_per_env_runner=2",
            "penalty.enabled=true",
            "penalty.unused_mode=off_reference",
            "curriculum.bidirectional=true",
            "curriculum.forward_fraction=0.5",
            "algorithm.name=rlpd",
            "algorithm.hidden_sizes=[32, 32]",
            "algorithm.sac.train_batch_size=64",
            "algorithm.sac.learning_starts=200",
            "algorithm.rlpd.critic_ensemble_size=3",
            "env.num_demos=2",
            "algorithm.rlpd.utd_ratio=0.5",
            "algorithm.rlpd.actor_update_every=2",
            "algorithm.rlpd.distill_weight=1.0",
        ],
    )
    algo = build_algorithm_config(exp).build_algo()
    try:
        demo_table = algo.demo_table
        assert demo_table is not None
        demos = list(algo.env_runner.env.unwrapped.call("demos")[0].trajectories[:2])
        # Every demo step is a row, cut after the first success (the env terminates there).
        assert 0 < len(demo_table) <= sum(t.length for t in demos)
        rows = demo_table.sample(2000)
        assert rows[IS_DEMO].min() == 1.0
        # Sparse reward relabelled: 1 exactly on the (terminal) success step, else 0, minus
        # ρ·p from the penalty path (p = 0 for a demo that is its own reference).
        success_rows = rows[Columns.TERMINATEDS] == 1.0
        assert success_rows.any()
        np.testing.assert_allclose(rows[Columns.REWARDS][success_rows], 1.0, atol=1e-6)
        np.testing.assert_allclose(rows[Columns.REWARDS][~success_rows], 0.0, atol=1e-6)

        steps = 0
        while steps < 400:
            result = algo.train()
            steps = result["env_runners"]["num_env_steps_sampled_lifetime"]
        learner = result["learners"]["default_policy"]
        online = algo.online_table.sample(4000)
        assert set(np.unique(online[IS_REVERSE]).tolist()) == {0.0, 1.0}
        assert online[IS_DEMO].max() == 0.0
        critic_steps = learner["rlpd/critic_updates"]
        # UTD 0.5 per env step from the training step that crossed learning_starts (its own
        # 2 samples included) on; the carried remainder is below 1 step.
        owed = 0.5 * (len(algo.online_table) - 200)
        assert owed - 1 <= critic_steps <= owed + 1.5
        assert learner["rlpd/actor_updates"] == critic_steps // 2
        assert learner["rlpd/batch_demo_fraction"] == pytest.approx(0.5)
        assert np.isfinite(learner["qf_loss"])
        # §VI.B's distillation term ran on the demo rows through the module's own distribution.
        assert np.isfinite(learner["rlpd/distill_loss"])
    finally:
        algo.stop()
