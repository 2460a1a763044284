"""TD-MPC2 (§VI.D) end to end on local Ray (2 CPUs) and the real CPU simulator.

PickCube-v1 from the session's motion-planning demo file (``pd_joint_delta_pos``; the demos give
the penalty's references and the reverse starts), a tiny world model and MPPI: two ``train()``
calls per Table I configuration (uniform seed steps and the pre-training updates, then planning),
both directions sampled when bidirectional; a checkpoint restores the world model, its target Q
heads, the planning switch and the replay; a remote EnvRunner plans with the learner's weights.
Needs ManiSkill with a working Vulkan device (`bash scripts/setup.sh --maniskill`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("mani_skill")

from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.core import DEFAULT_MODULE_ID

from bidirpen_ray import evaluation, metrics, training
from bidirpen_ray.algorithms.tdmpc2.tdmpc2 import BUFFER_STEPS, PLANNING, UPDATES
from bidirpen_ray.algorithms.tdmpc2.torch.tdmpc2_torch_learner import (
    CONSISTENCY_LOSS_KEY,
    POLICY_LOSS_KEY,
    REWARD_LOSS_KEY,
    VALUE_LOSS_KEY,
)
from bidirpen_ray.config.loader import load_config
from bidirpen_ray.config.schema import VARIANTS, ExperimentConfig
from bidirpen_ray.runtime.bridge import build_algorithm_config
from bidirpen_ray.runtime.demos import prepare_demos

ROLLOUT = 150
UTD = 0.05
#: Updates per iteration of ROLLOUT steps (the pre-training after the seed steps too).
UPDATES_PER_ITERATION = round(ROLLOUT * UTD)


def tiny_tdmpc2(demos: Path, variant: str, *extra: str) -> ExperimentConfig:
    penalty_on, bidirectional_on = VARIANTS[variant]
    exp = load_config(
        None,
        [
            "env.name=PickCube-v1",
            "env.control_mode=pd_joint_delta_pos",
            "env.reward_mode=sparse",
            f"env.demos={demos}",
            "env.num_envs_per_env_runner=1",
            "algorithm.name=tdmpc2",
            "algorithm.tdmpc2.latent_dim=16",
            "algorithm.tdmpc2.enc_dim=32",
            "algorithm.tdmpc2.mlp_dim=32",
            "algorithm.tdmpc2.num_samples=16",
            "algorithm.tdmpc2.num_elites=4",
            "algorithm.tdmpc2.num_pi_trajs=2",
            "algorithm.tdmpc2.iterations=2",
            "algorithm.tdmpc2.batch_size=16",
            f"algorithm.tdmpc2.seed_steps={ROLLOUT}",
            f"algorithm.tdmpc2.utd_ratio={UTD}",
            f"algorithm.tdmpc2.rollout_steps_per_iteration={ROLLOUT}",
            f"penalty.enabled={penalty_on}",
            "penalty.rho=0.5",
            f"curriculum.bidirectional={bidirectional_on}",
            f"stop.env_steps={2 * ROLLOUT}",
            "evaluation.episodes=2",
            "tracking.enabled=false",
            *extra,
        ],
    )
    prepare_demos(exp)
    return exp


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_seeds_plans_trains_and_evaluates(
    ray_local: None, pickcube_demos: Path, variant: str
) -> None:
    penalty_on, bidirectional_on = VARIANTS[variant]
    result = training.train(tiny_tdmpc2(pickcube_demos, variant))
    assert result.evaluation.episodes == 2
    first, last = result.history[0], result.history[-1]
    assert last.env_steps >= 2 * ROLLOUT
    # The first iteration's steps were the seed phase, then the pre-training updates; the
    # second iteration planned its steps and made as many updates again.
    assert first.metrics[metrics.learner_key(PLANNING)] == 1.0
    assert first.metrics[metrics.learner_key(UPDATES)] == UPDATES_PER_ITERATION
    assert last.metrics[metrics.learner_key(UPDATES)] == 2 * UPDATES_PER_ITERATION
    assert last.metrics[metrics.learner_key(BUFFER_STEPS)] >= 2 * ROLLOUT
    reverse = last.metrics.get(metrics.result_key(metrics.REVERSE_EPISODE_FRACTION), 0.0)
    assert (0.0 < reverse < 1.0) is bidirectional_on
    assert (metrics.result_key(metrics.PENALTY_TOTAL) in last.metrics) is penalty_on
    for key in (CONSISTENCY_LOSS_KEY, REWARD_LOSS_KEY, VALUE_LOSS_KEY, POLICY_LOSS_KEY):
        value = last.metrics[metrics.learner_key(key, metrics.DEFAULT_MODULE)]
        assert math.isfinite(value), key


def test_checkpoint_restores_model_target_switch_and_replay(
    ray_local: None, pickcube_demos: Path, tmp_path: Path
) -> None:
    exp = tiny_tdmpc2(pickcube_demos, "penalty_bidirectional")
    algo = build_algorithm_config(exp).build_algo()
    try:
        algo.train()
        state = algo.learner_group.get_state()["learner"]["rl_module"][DEFAULT_MODULE_ID]
        buffered, updates = len(algo.buffer), algo.updates
        path = algo.save_to_path(str(tmp_path / "checkpoint"))
    finally:
        algo.stop()
    assert float(np.asarray(state["planning"])) == 1.0
    assert any(k.startswith("world_model.target_q_heads.") for k in state)
    restored = Algorithm.from_checkpoint(path)
    try:
        again = restored.learner_group.get_state()["learner"]["rl_module"][DEFAULT_MODULE_ID]
        module = restored.get_module()
        assert module is not None
        runner_state = module.get_state()
        assert len(restored.buffer) == buffered
        assert restored.updates == updates
        assert restored.planning
        restored.train()  # goes on from the restored replay: planned steps and updates
        assert restored.updates == updates + UPDATES_PER_ITERATION
    finally:
        restored.stop()
    assert state.keys() == again.keys()
    for key, value in state.items():
        np.testing.assert_array_equal(np.asarray(again[key]), np.asarray(value), err_msg=key)
        np.testing.assert_array_equal(
            torch.as_tensor(runner_state[key]).numpy(), np.asarray(value), err_msg=key
        )


def test_demos_seed_the_replay_with_the_envs_dense_reward(
    ray_local: None, pickcube_demos: Path
) -> None:
    """``seed_demos`` with the dense reward and training episodes to the time limit: whole
    demos in the replay before any env step, their rewards the env's dense ones; then it trains."""
    from bidirpen_ray.demos.maniskill_format import load_demos

    exp = tiny_tdmpc2(
        pickcube_demos,
        "baseline",
        "env.reward_mode=dense",
        "env.terminate_on_success=false",
        "algorithm.tdmpc2.seed_demos=true",
        "env.num_demos=2",
    )
    demos = load_demos(pickcube_demos, env_id="PickCube-v1").trajectories[:2]
    algo = build_algorithm_config(exp).build_algo()
    try:
        assert len(algo.buffer) == sum(t.length for t in demos)
        stored = list(algo.buffer._episodes.values())
        assert [e.length for e in stored] == [t.length for t in demos]
        assert not any(e.terminated for e in stored)
        rewards = np.concatenate([e.rewards for e in stored])
        assert not np.isin(rewards, [0.0, 1.0]).all()  # dense, not the sparse relabelling
        algo.train()
        assert len(algo.buffer) >= sum(t.length for t in demos) + ROLLOUT
    finally:
        algo.stop()


def test_evaluation_of_a_planner_repeats_and_leaves_the_training_rng_alone(
    ray_local: None, pickcube_demos: Path
) -> None:
    """MPPI samples at evaluation too: seeded by ``evaluation.seed`` in a fork of torch's RNG,
    the same policy evaluates the same twice, and training's RNG stream does not move."""
    exp = tiny_tdmpc2(pickcube_demos, "baseline", "env.reward_mode=dense")
    algo = build_algorithm_config(exp).build_algo()
    try:
        algo.train()  # the seed phase and the pre-training updates: planning from here on
        module = algo.get_module()
        assert module is not None
        assert float(module.planning) == 1.0  # type: ignore[attr-defined]
        torch.manual_seed(123)
        before = torch.get_rng_state()
        first = evaluation.evaluate_module(module, exp, episodes=2)
        assert torch.equal(torch.get_rng_state(), before)
        second = evaluation.evaluate_module(module, exp, episodes=2)
        # Dense returns over 2 x 50 planned steps: equal only if every action was.
        assert first == second
        reseeded = evaluation.evaluate_module(
            module,
            exp.model_copy(
                update={
                    "evaluation": exp.evaluation.model_copy(
                        update={"seed": exp.evaluation.seed + 1}
                    )
                }
            ),
            episodes=2,
        )
        assert reseeded.return_mean != first.return_mean
    finally:
        algo.stop()


def test_remote_env_runner_plans_with_the_learners_weights(
    ray_local: None, pickcube_demos: Path
) -> None:
    exp = tiny_tdmpc2(pickcube_demos, "baseline", "algorithm.num_env_runners=1")
    algo = build_algorithm_config(exp).build_algo()
    try:
        result = algo.train()
        learner_state = algo.learner_group.get_state()["learner"]["rl_module"][DEFAULT_MODULE_ID]
        runner_states = algo.env_runner_group.foreach_env_runner(
            lambda runner: runner.module.get_state(), local_env_runner=False
        )
    finally:
        algo.stop()
    assert result[metrics.ENV_RUNNERS][metrics.RLLIB_ENV_STEPS_LIFETIME] >= ROLLOUT
    assert runner_states
    for state in runner_states:
        for key in ("planning", "world_model.encoder.0.weight", "world_model.q_heads.out.bias"):
            np.testing.assert_array_equal(
                torch.as_tensor(state[key]).numpy(), np.asarray(learner_state[key]), err_msg=key
            )
