"""BidirPPO, PPO + KL and PPO-Lagrangian on local Ray: all four configurations, the penalty's
placement before GAE (numerically), checkpoints."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from grid_evaluation import assert_grid_evaluation
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.evaluation.postprocessing import Postprocessing
from support import assert_same_run, seeded_run

from bidirpen_ray import metrics
from bidirpen_ray.config import VARIANTS, load_config
from bidirpen_ray.connectors import RAW_REWARDS, episode_penalties
from bidirpen_ray.envs.grid_paths import ACTION_INDEX
from bidirpen_ray.runtime.bridge import build_algorithm_config, env_config_for
from bidirpen_ray.runtime.demos import prepare_demos
from bidirpen_ray.runtime.env_factory import make_training_env
from bidirpen_ray.training import train

TINY = [
    "env.name=GridMaze-5x5-v0",
    "env.num_envs_per_env_runner=2",
    "algorithm.train_batch_size=256",
    "algorithm.minibatch_size=64",
    "algorithm.num_epochs=2",
    "stop.env_steps=500",
    "evaluation.episodes=5",
    "tracking.enabled=false",
    "env.num_demos=4",
    "algorithm.kl_target.bc_epochs=20",
]
ALGORITHMS = ("ppo", "ppo_kl", "ppo_lagrangian")


def variant_overrides(variant: str) -> list[str]:
    penalty_on, bidirectional_on = VARIANTS[variant]
    return [f"penalty.enabled={penalty_on}", f"curriculum.bidirectional={bidirectional_on}"]


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_each_configuration_trains(ray_local: None, algorithm: str, variant: str) -> None:
    exp = load_config(None, [*TINY, f"algorithm.name={algorithm}", *variant_overrides(variant)])
    result = train(exp)
    last = result.history[-1].metrics
    module = metrics.DEFAULT_MODULE
    for name in ("total_loss", "policy_loss", "vf_loss"):
        assert math.isfinite(last[metrics.learner_key(name, module)]), name
    assert metrics.result_key(metrics.SUCCESS_RATE) in last
    penalty_key = metrics.learner_key(metrics.PENALTY_TOTAL)
    if exp.penalty.enabled:
        # A policy trained for 500 steps leaves the reference: P_total is strictly positive.
        assert last[penalty_key] > 0.0
    else:
        assert penalty_key not in last
    if algorithm == "ppo_kl":
        # π_θ after two updates is not the behaviour-cloned π_target: the KL is positive.
        assert last[metrics.learner_key(metrics.KL_TARGET, module)] > 0.0
    if algorithm == "ppo_lagrangian" and exp.penalty.enabled:
        # λ_L starts at 0 and grows by η (Ĵ_c − d) with cost limit d = 0 < Ĵ_c each update.
        assert exp.algorithm.lagrangian.initial_multiplier == 0.0
        assert exp.algorithm.lagrangian.cost_limit == 0.0
        assert last[metrics.learner_key(metrics.LAGRANGE_MULTIPLIER, module)] > 0.0
    assert_grid_evaluation(result.evaluation, exp)


def hand_made_episode(env_config: dict[str, Any], names: list[str]) -> SingleAgentEpisode:
    """Roll the real env with fixed actions into an episode, as an EnvRunner would record it."""
    env = make_training_env(env_config)
    obs, info = env.reset(seed=0, options={"direction": "forward", "start_cell": (0, 0)})
    episode = SingleAgentEpisode(observations=[obs], infos=[info], len_lookback_buffer=0)
    for name in names:
        action = ACTION_INDEX[name]
        obs, reward, terminated, truncated, info = env.step(action)
        episode.add_env_step(
            obs,
            action,
            float(reward),
            infos=info,
            terminated=terminated,
            truncated=truncated,
            extra_model_outputs={
                Columns.ACTION_LOGP: np.float32(math.log(1 / 8)),
                Columns.ACTION_DIST_INPUTS: np.zeros(8, dtype=np.float32),
            },
        )
    return episode


def test_penalty_reaches_gae_exactly(ray_local: None) -> None:
    """Value targets from the learner pipeline = GAE by hand on r'_t = r_t − ρ p_t."""
    exp = load_config(
        None,
        [*TINY, "penalty.enabled=true", "penalty.rho=0.5", "curriculum.bidirectional=false"],
    )
    algo = build_algorithm_config(exp).build_algo()
    try:
        learner = algo.learner_group._learner  # local learner (num_learners=0)
        names = ["down", "down_right", "down_right", "right", "down", "right"]  # §III.D detour
        episode = hand_made_episode(env_config_for(exp), names)
        episode.to_numpy()
        raw = np.array(episode.get_rewards(), dtype=np.float64, copy=True)
        p_t, _ = episode_penalties([episode], exp.penalty.spec())
        adjusted = raw - 0.5 * p_t[0, : len(raw)]
        assert p_t.sum() > 0  # the detour is penalised
        assert episode.is_terminated  # it ends on the goal

        batch = learner._learner_connector(
            rl_module=learner.module, batch={}, episodes=[episode], metrics=learner.metrics
        )
        module_batch = batch[metrics.DEFAULT_MODULE]
        np.testing.assert_allclose(episode.custom_data[RAW_REWARDS], raw)

        module = learner.module[metrics.DEFAULT_MODULE]
        obs = torch.as_tensor(np.asarray(episode.get_observations()), dtype=torch.float32)
        with torch.no_grad():
            values = module.compute_values({Columns.OBS: obs}).numpy().astype(np.float64)
        gamma, lam = exp.algorithm.gamma, exp.algorithm.gae_lambda
        T = len(adjusted)
        values[T] = 0.0  # terminated: no bootstrap beyond the goal
        advantages = np.zeros(T)
        running = 0.0
        for t in reversed(range(T)):
            delta = adjusted[t] + gamma * values[t + 1] - values[t]
            running = delta + gamma * lam * running
            advantages[t] = running
        expected_targets = advantages + values[:T]
        got = module_batch[Postprocessing.VALUE_TARGETS].cpu().numpy()
        # The batch has one extra (bootstrap) row per episode, masked out of the loss.
        mask = module_batch[Columns.LOSS_MASK].cpu().numpy().astype(bool)
        assert mask.sum() == T
        assert len(got) == T + 1
        np.testing.assert_allclose(got[mask], expected_targets, rtol=1e-5, atol=1e-6)
        # And the shaped rewards differ from the raw ones, so the check above can fail.
        assert not np.allclose(adjusted, raw)
    finally:
        algo.stop()


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_checkpoint_restore_gives_identical_actions(
    ray_local: None, tmp_path: Path, algorithm: str
) -> None:
    exp = load_config(
        None, [*TINY, f"algorithm.name={algorithm}", *variant_overrides("penalty_bidirectional")]
    )
    prepare_demos(exp)  # the run loop's first step; built directly here
    algo = build_algorithm_config(exp).build_algo()
    try:
        algo.train()
        path = algo.save_to_path(str(tmp_path / "ckpt"))
        obs = torch.as_tensor(
            np.stack([make_training_env(env_config_for(exp)).reset(seed=s)[0] for s in range(8)])
        )
        before = algo.get_module().forward_inference({Columns.OBS: obs})
    finally:
        algo.stop()
    restored = Algorithm.from_checkpoint(path)
    try:
        after = restored.get_module().forward_inference({Columns.OBS: obs})
        torch.testing.assert_close(
            before[Columns.ACTION_DIST_INPUTS], after[Columns.ACTION_DIST_INPUTS]
        )
        if algorithm == "ppo_lagrangian":
            assert float(restored.get_module().lagrange_multiplier) == pytest.approx(
                float(algo.get_module().lagrange_multiplier)
            )
    finally:
        restored.stop()


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_a_seeded_run_repeats_on_one_machine(ray_local: None, algorithm: str) -> None:
    """Same seed, same machine: the same iterations (two, here) and the same learned weights."""

    def run() -> tuple[list[int], dict[str, np.ndarray]]:
        exp = load_config(
            None,
            [*TINY, f"algorithm.name={algorithm}", *variant_overrides("penalty_bidirectional")],
        )
        prepare_demos(exp)
        return seeded_run(exp)

    first = run()
    assert len(first[0]) >= 2
    assert_same_run(first, run())
