"""Diffusion Policy (§VI.C) end to end on local Ray (2 CPUs) and the real CPU simulator.

PickCube-v1 from the session's motion-planning demo file (``pd_joint_delta_pos``), a tiny UNet:
one ``train()`` per Table I configuration samples rollouts (reverse starts when bidirectional),
trains on demos + rollouts through Ray Data and evaluates with chunked execution; RLlib's
EnvRunner starts every episode from the module's initial state (a fresh chunk at t = 0); a
checkpoint restores the noise net, its EMA copy and the normaliser. Needs ManiSkill with a
working Vulkan device (`bash scripts/setup.sh --maniskill`).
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
from ray.rllib.core.columns import Columns

from bidirpen_ray import metrics, training
from bidirpen_ray.algorithms.diffusion_policy.diffusion_policy import (
    DEMO_WINDOWS,
    ROLLOUT_WINDOWS,
)
from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_learner import (
    AUX_LOSS_KEY,
    DEMO_SHARE_KEY,
    DENOISE_LOSS_KEY,
)
from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module import QUEUED
from bidirpen_ray.config.loader import load_config
from bidirpen_ray.config.schema import VARIANTS, ExperimentConfig
from bidirpen_ray.runtime.bridge import build_algorithm_config
from bidirpen_ray.runtime.demos import prepare_demos

ACTION_HORIZON = 4


def tiny_dp(demos: Path, variant: str, *extra: str) -> ExperimentConfig:
    penalty_on, bidirectional_on = VARIANTS[variant]
    exp = load_config(
        None,
        [
            "env.name=PickCube-v1",
            "env.control_mode=pd_joint_delta_pos",
            f"env.demos={demos}",
            "env.num_envs_per_env_runner=1",
            "algorithm.name=dp",
            "algorithm.dp.down_dims=[16, 32]",
            "algorithm.dp.n_groups=4",
            "algorithm.dp.step_embed_dim=16",
            "algorithm.dp.kernel_size=3",
            "algorithm.dp.prediction_horizon=8",
            f"algorithm.dp.action_horizon={ACTION_HORIZON}",
            "algorithm.dp.num_inference_steps=2",
            "env.num_demos=4",
            "algorithm.dp.batch_size=32",
            "algorithm.dp.gradient_steps_per_iteration=3",
            "algorithm.dp.rollout_steps_per_iteration=150",
            f"penalty.enabled={penalty_on}",
            "penalty.rho=0.5",
            f"curriculum.bidirectional={bidirectional_on}",
            "stop.iterations=1",
            "stop.env_steps=100000",
            "evaluation.episodes=2",
            "tracking.enabled=false",
            *extra,
        ],
    )
    prepare_demos(exp)
    return exp


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_samples_trains_and_evaluates(
    ray_local: None, pickcube_demos: Path, variant: str
) -> None:
    penalty_on, bidirectional_on = VARIANTS[variant]
    result = training.train(tiny_dp(pickcube_demos, variant))
    assert result.evaluation.episodes == 2
    assert result.evaluation.episode_length_mean == 50  # PickCube's limit; a random DP fails
    last = result.history[-1]
    assert last.env_steps >= 150  # self-imitation sampled whole episodes
    reverse = last.metrics.get(metrics.result_key(metrics.REVERSE_EPISODE_FRACTION), 0.0)
    assert (0.0 < reverse < 1.0) is bidirectional_on  # both directions, or forward only
    assert (metrics.result_key(metrics.PENALTY_TOTAL) in last.metrics) is penalty_on
    learner = {k: v for k, v in last.metrics.items() if k.startswith(metrics.LEARNERS)}
    assert learner[metrics.learner_key(DEMO_WINDOWS)] > 0  # the training set, in the report
    assert learner[metrics.learner_key(ROLLOUT_WINDOWS)] == 0  # no rollout succeeded
    denoise = learner[metrics.learner_key(DENOISE_LOSS_KEY, metrics.DEFAULT_MODULE)]
    assert math.isfinite(denoise)
    assert 0 < denoise < 3
    # no rollout succeeded (untrained), so every window is a demo's
    assert learner[metrics.learner_key(DEMO_SHARE_KEY, metrics.DEFAULT_MODULE)] == 1.0
    aux_key = metrics.learner_key(AUX_LOSS_KEY, metrics.DEFAULT_MODULE)
    assert (aux_key in learner) is penalty_on
    if penalty_on:
        assert 0.0 <= learner[aux_key] <= 1.0


def test_env_runner_starts_every_episode_with_a_fresh_chunk(
    ray_local: None, pickcube_demos: Path
) -> None:
    exp = tiny_dp(pickcube_demos, "baseline")
    algo = build_algorithm_config(exp).build_algo()
    try:
        episodes = algo.env_runner.sample(num_episodes=2, explore=True)
    finally:
        algo.stop()
    finished = [e for e in episodes if e.is_done]
    assert len(finished) >= 2
    for episode in finished:
        queued = np.asarray(episode.get_extra_model_outputs(Columns.STATE_OUT)[QUEUED])
        # t = 0 samples a chunk (T_a − 1 left after the first action), then counts down to 0
        # and refills: the queue never carries over from the previous episode.
        expected = [(ACTION_HORIZON - 1 - t % ACTION_HORIZON) for t in range(len(episode))]
        assert queued.reshape(-1).tolist() == expected


def test_checkpoint_restores_noise_net_ema_and_normalizer(
    ray_local: None, pickcube_demos: Path, tmp_path: Path
) -> None:
    exp = tiny_dp(pickcube_demos, "penalty_bidirectional", "algorithm.dp.self_imitation=false")
    algo = build_algorithm_config(exp).build_algo()
    try:
        algo.train()
        state = algo.learner_group.get_state()["learner"]["rl_module"][DEFAULT_MODULE_ID]
        path = algo.save_to_path(str(tmp_path / "checkpoint"))
    finally:
        algo.stop()
    assert float(np.asarray(state["ema_updates"])) == 3
    assert np.asarray(state["obs_high"]).max() > np.asarray(state["obs_low"]).min()
    restored = Algorithm.from_checkpoint(path)
    try:
        again = restored.learner_group.get_state()["learner"]["rl_module"][DEFAULT_MODULE_ID]
        module = restored.get_module()
        assert module is not None
        runner_state = module.get_state()
    finally:
        restored.stop()
    assert state.keys() == again.keys()
    assert any(k.startswith("ema_net.") for k in state)
    for key, value in state.items():
        np.testing.assert_array_equal(np.asarray(again[key]), np.asarray(value), err_msg=key)
        # the EnvRunner's copy (the one acting) has the restored weights too
        np.testing.assert_array_equal(
            torch.as_tensor(runner_state[key]).numpy(), np.asarray(value), err_msg=key
        )


@pytest.mark.parametrize("remote", ["algorithm.num_env_runners=1", "algorithm.num_learners=1"])
def test_remote_env_runner_or_remote_learner_trains_and_syncs(
    ray_local: None, pickcube_demos: Path, remote: str
) -> None:
    """A remote EnvRunner samples, or a remote learner reads its Ray Data iterator and trains;
    the EnvRunners act with the learner's weights after the sync."""
    exp = tiny_dp(
        pickcube_demos,
        "penalty_bidirectional",
        remote,
        "algorithm.dp.rollout_steps_per_iteration=60",
    )
    algo = build_algorithm_config(exp).build_algo()
    try:
        result = algo.train()
        learner_state = algo.learner_group.get_state()["learner"]["rl_module"][DEFAULT_MODULE_ID]
        runner_states = algo.env_runner_group.foreach_env_runner(
            lambda runner: runner.module.get_state(), local_env_runner=True
        )
    finally:
        algo.stop()
    assert result[metrics.ENV_RUNNERS][metrics.RLLIB_ENV_STEPS_LIFETIME] >= 60
    learner = result[metrics.LEARNERS][DEFAULT_MODULE_ID]
    assert math.isfinite(learner[DENOISE_LOSS_KEY])
    assert float(np.asarray(learner_state["ema_updates"])) == 3
    assert runner_states
    for state in runner_states:
        for key in ("ema_net.final.1.weight", "obs_low", "obs_high"):
            np.testing.assert_array_equal(
                torch.as_tensor(state[key]).numpy(), np.asarray(learner_state[key])
            )


def test_plain_dp_trial_curves_in_mlflow_run_over_iterations(
    ray_local: None, pickcube_demos: Path, tmp_path: Path
) -> None:
    """Plain DP samples no env steps: its trial's MLflow curves step by iteration (1, 2, 3),
    not all at env step 0 (where the points would pile up)."""
    from mlflow.tracking import MlflowClient

    from bidirpen_ray.tune.runner import run_job

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    exp = tiny_dp(
        pickcube_demos,
        "baseline",
        "algorithm.dp.self_imitation=false",
        "stop.iterations=3",
        "tracking.enabled=true",
        f"tracking.tracking_uri={uri}",
        "tracking.experiment_name=dp-steps",
        f"tune.storage_path={tmp_path / 'ray_results'}",
        "ablation.algorithms=[dp]",
        "ablation.variants=[baseline]",
        "ablation.seeds=[0]",
    )
    result = run_job(exp, "ablation")
    assert [t.status for t in result.trials] == ["done"]
    client = MlflowClient(tracking_uri=uri)
    (experiment,) = [e for e in client.search_experiments() if e.name == "dp-steps"]
    (trial_run,) = [
        r
        for r in client.search_runs([experiment.experiment_id])
        if "score" in r.data.metrics and r.info.run_name != "ablation:" + exp.name
    ]
    steps = [m.step for m in client.get_metric_history(trial_run.info.run_id, "score")]
    assert steps == [1, 2, 3], steps
