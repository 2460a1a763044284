"""SAC (§VI.E) and RLPD (§VI.B) end to end on local Ray (2 CPUs): every Table I configuration.

* ``train()`` runs each algorithm × variant to a few hundred env steps and evaluates it; its
  history holds the EnvRunner and the learner metrics (losses, penalty terms, demo share).
* The penalty reaches the learner through the replay buffer: the learner connector's columns
  of replayed transitions are compared with the infos the env wrote.
* Checkpoints restore to identical deterministic actions (and, for RLPD, the critic ensemble),
  and a resumed run continues the curricula and the replay.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from grid_evaluation import assert_grid_evaluation
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.rl_module import RLModule
from support import assert_same_run, seeded_run

from bidirpen_ray import metrics, training
from bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd import BidirRLPD
from bidirpen_ray.algorithms.bidir_sac.transition_replay_buffer import TransitionReplayBuffer
from bidirpen_ray.config import VARIANTS, ExperimentConfig, load_config
from bidirpen_ray.connectors.add_info_column_to_batch import IS_REVERSE
from bidirpen_ray.connectors.add_transition_penalty_to_batch import OPTIMAL_ACTIONS, STEP_PENALTY
from bidirpen_ray.curriculum.callback import CurriculumCallback, curriculum_callback
from bidirpen_ray.runtime.bridge import build_algorithm_config, env_config_for
from bidirpen_ray.runtime.demos import prepare_demos
from bidirpen_ray.runtime.env_factory import make_training_env

BATCH = 32
DEMO_FRACTION = 0.25  # not RLPD's 0.5, so a sampler that ignores the setting is caught
UTD = 2
TINY = [
    "env.name=GridMaze-5x5-v0",
    "env.num_envs_per_env_runner=4",
    "algorithm.hidden_sizes=[32, 32]",
    f"algorithm.sac.train_batch_size={BATCH}",
    "algorithm.sac.learning_starts=64",
    "algorithm.sac.replay_capacity=5000",
    "algorithm.rlpd.critic_ensemble_size=3",
    "algorithm.rlpd.critic_subset_size=2",
    f"algorithm.rlpd.utd_ratio={UTD}",
    f"algorithm.rlpd.demo_fraction={DEMO_FRACTION}",
    "env.num_demos=4",
    "stop.env_steps=300",
    "evaluation.episodes=5",
    "tracking.enabled=false",
]
ALGORITHMS = ("sac", "rlpd")
LOSS_KEYS = ("qf_loss", "policy_loss", "alpha_loss", "total_loss")


def tiny_experiment(algorithm: str, variant: str, *extra: str) -> ExperimentConfig:
    """The experiment, with its demos (reverse starts, RLPD's offline half) prepared."""
    penalty_on, bidirectional_on = VARIANTS[variant]
    exp = load_config(
        None,
        [
            *TINY,
            f"algorithm.name={algorithm}",
            f"penalty.enabled={penalty_on}",
            f"curriculum.bidirectional={bidirectional_on}",
            *extra,
        ],
    )
    prepare_demos(exp)
    return exp


def learner_metric(name: str) -> str:
    return metrics.learner_key(name, metrics.DEFAULT_MODULE)


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_every_variant_trains_and_evaluates(ray_local: None, algorithm: str, variant: str) -> None:
    penalty_on, bidirectional_on = VARIANTS[variant]
    exp = tiny_experiment(algorithm, variant)
    result = training.train(exp)

    assert result.history[-1].env_steps >= exp.stop.env_steps
    assert result.evaluation.episodes == 5
    assert_grid_evaluation(result.evaluation, exp)

    # EnvRunner side (callback): the penalty is in the env's rewards only when it is on.
    last = result.history[-1].metrics
    assert metrics.result_key(metrics.SUCCESS_RATE) in last
    assert metrics.result_key(metrics.RAW_RETURN_MEAN) in last
    assert (metrics.result_key(metrics.PENALTY_TOTAL) in last) is penalty_on
    reverse_key = metrics.result_key(metrics.REVERSE_EPISODE_FRACTION)
    reverse_shares = [r.metrics.get(reverse_key, 0.0) for r in result.history]
    assert (max(reverse_shares) > 0.0) is bidirectional_on

    # Learner side, every iteration that trained.
    trained = [r.metrics for r in result.history if learner_metric("qf_loss") in r.metrics]
    assert trained, "the learner never trained: learning_starts too high for stop.env_steps"
    stats = trained[-1]
    for name in LOSS_KEYS:
        assert math.isfinite(stats[learner_metric(name)]), (name, stats[learner_metric(name)])
    reverse_batch_share = stats[learner_metric(metrics.SAC_BATCH_REVERSE_FRACTION)]
    if bidirectional_on:
        # The replay holds forward and reverse episodes (and RLPD's demos are forward), so a
        # replayed batch mixes both directions.
        assert 0.0 < reverse_batch_share < 1.0
        assert math.isfinite(stats[learner_metric(metrics.SAC_QF_MEAN_REVERSE)])
    else:
        assert reverse_batch_share == 0.0
        assert learner_metric(metrics.SAC_QF_MEAN_REVERSE) not in stats
    for name in (metrics.SAC_BATCH_STEP_PENALTY, metrics.SAC_POLICY_PENALTY):
        if penalty_on:
            # Random early policies leave the reference: the replayed p_t and the §VI.E
            # policy term are both strictly positive.
            assert stats[learner_metric(name)] > 0.0, name
        else:
            assert learner_metric(name) not in stats, name
    if algorithm == "rlpd":
        # Symmetric sampling with the configured share, measured on the learner's batches.
        demo_share = round(DEMO_FRACTION * BATCH) / BATCH
        shares = [m[learner_metric(metrics.RLPD_BATCH_DEMO_FRACTION)] for m in trained]
        assert shares == pytest.approx([demo_share] * len(trained))
        actor_updates = stats[learner_metric(metrics.RLPD_ACTOR_UPDATES)]
        critic_updates = stats[learner_metric(metrics.RLPD_CRITIC_UPDATES)]
        assert actor_updates > 0
        # actor_update_every = 1: the actor steps with every critic step.
        assert critic_updates == actor_updates
        # utd_ratio gradient steps per env step sampled from the training step that crossed
        # learning_starts on (that step's own samples included).
        after = result.history[-1].env_steps - exp.algorithm.sac.learning_starts
        per_step = exp.env.num_envs_per_env_runner
        assert UTD * (after - per_step) <= critic_updates <= UTD * (after + per_step)


def test_replayed_transitions_carry_the_env_side_penalty(ray_local: None) -> None:
    """The mechanism of §VI.E on RLlib 2.60: r' and p_t, A*_s and D survive replay."""
    exp = tiny_experiment("sac", "penalty_bidirectional")
    algo = build_algorithm_config(exp).build_algo()
    try:
        assert isinstance(algo.local_replay_buffer, TransitionReplayBuffer)
        algo.train()
        episodes = algo.local_replay_buffer.sample(
            num_items=64, n_step=1, gamma=exp.algorithm.gamma, sample_episodes=True
        )
        learner = algo.learner_group._learner
        assert learner is not None
        batch = learner._learner_connector(
            rl_module=learner.module, batch={}, episodes=episodes, shared_data={}
        )[DEFAULT_MODULE_ID]
    finally:
        algo.stop()

    starts = [episode.get_infos(0) for episode in episodes]
    ends = [episode.get_infos(-1) for episode in episodes]
    expected_mask = np.stack([info["optimal_actions"] for info in starts])
    np.testing.assert_array_equal(np.asarray(batch[OPTIMAL_ACTIONS]), expected_mask)
    np.testing.assert_allclose(
        np.asarray(batch[STEP_PENALTY]), [info["penalty"] for info in ends], rtol=1e-6
    )
    np.testing.assert_array_equal(
        np.asarray(batch[IS_REVERSE]), [float(info["is_reverse"]) for info in starts]
    )
    # The stored reward is the shaped one: r' = r − ρ · p_t.
    rho = exp.penalty.rho
    shaped = [info["raw_reward"] - rho * info["penalty"] for info in ends]
    np.testing.assert_allclose(np.asarray(batch[Columns.REWARDS]), shaped, rtol=1e-5, atol=1e-7)
    assert np.asarray(batch[STEP_PENALTY]).max() > 0.0


def _deterministic_actions(module: RLModule, observations: np.ndarray) -> np.ndarray:
    """Actions the evaluation protocol would take (``evaluation.evaluate_module``'s path)."""
    with torch.no_grad():
        out = module.forward_inference({Columns.OBS: torch.as_tensor(observations)})
    dist = module.get_inference_action_dist_cls().from_logits(out[Columns.ACTION_DIST_INPUTS])
    return np.asarray(dist.to_deterministic().sample())


def _probe_observations(exp: ExperimentConfig, n: int = 6) -> np.ndarray:
    env = make_training_env(env_config_for(exp, evaluation=True))
    try:
        return np.stack([env.reset(seed=1000 + i)[0] for i in range(n)])
    finally:
        env.close()


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_checkpoint_restores_identical_deterministic_actions(
    ray_local: None, tmp_path: Path, algorithm: str
) -> None:
    exp = tiny_experiment(algorithm, "penalty_bidirectional", "stop.env_steps=200")
    observations = _probe_observations(exp)
    algo = build_algorithm_config(exp).build_algo()
    try:
        while algo.train()["env_runners"][metrics.RLLIB_ENV_STEPS_LIFETIME] < exp.stop.env_steps:
            pass
        module = algo.get_module()
        assert module is not None
        before = _deterministic_actions(module, observations)
        learner_state = algo.learner_group.get_state()
        path = algo.save_to_path(str(tmp_path / "checkpoint"))
    finally:
        algo.stop()

    restored = Algorithm.from_checkpoint(path)
    try:
        module = restored.get_module()
        assert module is not None
        after = _deterministic_actions(module, observations)
        restored_state = restored.learner_group.get_state()
    finally:
        restored.stop()
    np.testing.assert_array_equal(after, before)
    weights = learner_state["learner"]["rl_module"][DEFAULT_MODULE_ID]
    restored_weights = restored_state["learner"]["rl_module"][DEFAULT_MODULE_ID]
    assert weights.keys() == restored_weights.keys()
    if algorithm == "rlpd":
        # The batched critic ensemble is registered: its stacked weights (one slice per
        # member) and its target's are in the state.
        size = exp.algorithm.rlpd.critic_ensemble_size
        stacked = [key for key in weights if key.startswith("qf_ensemble.weights.")]
        assert stacked
        assert all(np.asarray(weights[key]).shape[0] == size for key in stacked)
        assert any(key.startswith("target_qf_ensemble.weights.") for key in weights)
    for key, value in weights.items():
        np.testing.assert_array_equal(np.asarray(restored_weights[key]), np.asarray(value))


def _runner_pointers(run: training.TrainingRun) -> list[list[int]]:
    """Every sub-env's reverse pointers t_i, as the EnvRunners' curriculum wrappers hold them."""
    gathered = run.algorithm.env_runner_group.foreach_env_runner(
        lambda er: [
            s["reverse"]["start_pointers"] for s in er.env.unwrapped.call("curriculum_state")
        ],
        local_env_runner=True,
    )
    return [pointers for runner in gathered for pointers in runner]


def _curriculum(run: training.TrainingRun) -> CurriculumCallback:
    callback = curriculum_callback(run.algorithm)
    assert callback is not None
    return callback


def _replay_rows(algo: Algorithm) -> dict[str, np.ndarray]:
    """What the algorithm replays from: RLPD's online table, SAC's episode buffer (its count)."""
    if isinstance(algo, BidirRLPD):
        return algo.online_table.sample_all()
    assert algo.local_replay_buffer is not None
    return {"timesteps": np.array([algo.local_replay_buffer.get_num_timesteps()])}


def _demo_rows(algo: Algorithm) -> dict[str, np.ndarray]:
    """RLPD's offline table (SAC has none)."""
    if isinstance(algo, BidirRLPD) and algo.demo_table is not None:
        return algo.demo_table.sample_all()
    return {}


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_resumed_run_continues_the_curriculum_and_the_replay(
    ray_local: None, tmp_path: Path, algorithm: str
) -> None:
    """A checkpoint carries the driver's curricula (pushed to the EnvRunners on restore) and the
    replay: without them a resumed trial restarts every t_i at its demo's end and learns from an
    empty buffer (RLlib's new API stack checkpoints neither)."""
    exp = tiny_experiment(
        algorithm,
        "penalty_bidirectional",
        "stop.env_steps=400",
        "curriculum.reverse.success_streak=1",
    )
    fresh = training.TrainingRun(exp)
    with fresh:
        initial = _curriculum(fresh).state_dict()
        for _ in fresh.iterations():
            pass
        saved = _curriculum(fresh).state_dict()
        rows = _replay_rows(fresh.algorithm)
        demo_rows = _demo_rows(fresh.algorithm)
        fresh.save(tmp_path)
    # The run moved the frontier, so a restart from the demos' ends would be caught.
    assert saved["episodes_recorded"] > 0
    assert saved["reverse"]["start_pointers"] != initial["reverse"]["start_pointers"]
    assert len(next(iter(rows.values()))) > 0

    resumed = training.TrainingRun(exp)
    with resumed:
        resumed.restore(tmp_path)
        assert _curriculum(resumed).state_dict() == saved
        assert resumed.iteration == fresh.iteration
        pointers = saved["reverse"]["start_pointers"]
        runner_pointers = _runner_pointers(resumed)
        assert runner_pointers  # every sub-env's wrapper answered
        assert runner_pointers == [pointers] * len(runner_pointers)
        restored_rows = _replay_rows(resumed.algorithm)
        assert restored_rows.keys() == rows.keys()
        for column, values in rows.items():
            np.testing.assert_array_equal(restored_rows[column], values)
        restored_demo = _demo_rows(resumed.algorithm)
        assert restored_demo.keys() == demo_rows.keys()
        for column, values in demo_rows.items():
            np.testing.assert_array_equal(restored_demo[column], values)
        # And it goes on from there: one more iteration trains on the restored replay.
        next(resumed.iterations())


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_a_seeded_run_repeats_on_one_machine(ray_local: None, algorithm: str) -> None:
    """Same seed, same machine: the same iterations and the same learned weights. RLlib's SAC
    ends an iteration after at least a second (boundaries move with the load) and draws its
    replay from OS entropy; both broke repeatability (grid 5x5, 1500 steps: 1.00 and 0.61)."""

    def run() -> tuple[list[int], dict[str, np.ndarray]]:
        exp = tiny_experiment(algorithm, "penalty_bidirectional", "stop.env_steps=300", "seed=5")
        return seeded_run(exp)

    assert_same_run(run(), run())
