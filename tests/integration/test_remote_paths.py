"""The paths a cluster uses: every algorithm x the four configurations with remote EnvRunners
(``num_env_runners=1``) and with a remote learner (``num_learners=1``), a few hundred steps each.

Episodes that cross Ray's object store hold read-only arrays (the PPO penalty once crashed on them:
"assignment destination is read-only"). Inside the learner, a probe (`learner_probe`) records the
episodes as they arrived and the batch the loss sees. The test recomputes, from the arrived
episodes' infos alone and without any of the package's penalty code:

* the raw reward of every step (the grid pays 1 on reaching its target, else 0),
* p_t = ω_D · (ω_dev · ||φ(s_{t+1}) − s*_{k}||₂ + ω_unused · C_unused · 1(a_t ∉ A*_t)),
  s*_k = τ*[min(k, T*)] with k the elapsed steps after step t (docs/method.md "Deviation"),

and asserts the learner's reward column equals r − ρ·p_t (PPO, PPO + KL, SAC, RLPD; r alone for
PPO-Lagrangian and with the penalty off), its value targets equal GAE over those rewards (RLlib's
own `compute_value_targets` on the probe's value estimates), and PPO-Lagrangian's cost targets
equal GAE over the recomputed p_t.
"""

from __future__ import annotations

import math
from typing import Any

import learner_probe
import numpy as np
import pytest
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.evaluation.postprocessing import Postprocessing
from ray.rllib.utils.postprocessing.value_predictions import compute_value_targets

from bidirpen_ray import metrics
from bidirpen_ray.config import VARIANTS, ExperimentConfig, load_config
from bidirpen_ray.connectors.cost_advantage_estimation import COST_VALUE_TARGETS
from bidirpen_ray.evaluation import evaluate_module
from bidirpen_ray.runtime.bridge import build_algorithm_config
from bidirpen_ray.runtime.demos import prepare_demos

RHO = 0.5  # large, so that r − ρ·p_t and r differ by far more than float error
TINY = [
    "env.name=GridMaze-5x5-v0",
    "env.num_envs_per_env_runner=2",
    "algorithm.hidden_sizes=[16, 16]",
    "algorithm.train_batch_size=128",
    "algorithm.minibatch_size=64",
    "algorithm.num_epochs=1",
    "env.num_demos=2",
    "algorithm.kl_target.bc_epochs=5",
    "algorithm.sac.train_batch_size=32",
    "algorithm.sac.learning_starts=64",
    "algorithm.sac.n_step=1",
    "algorithm.rlpd.critic_ensemble_size=2",
    "algorithm.rlpd.critic_subset_size=2",
    "algorithm.rlpd.utd_ratio=2",
    f"penalty.rho={RHO}",
    "evaluation.episodes=3",
    "tracking.enabled=false",
]
ALGORITHMS = ("ppo", "ppo_kl", "ppo_lagrangian", "sac", "rlpd")
PLACEMENTS = {
    "remote_env_runner": ["algorithm.num_env_runners=1", "algorithm.num_learners=0"],
    "remote_learner": ["algorithm.num_env_runners=0", "algorithm.num_learners=1"],
}
#: Env steps after which a run stops at the latest (it stops earlier once the learner trained).
MAX_STEPS = 600
#: Algorithms that build train batches on the driver from the episodes that arrived there
#: (BidirRLPD's transition tables): the learner gets a batch, not episodes.
BATCH_BUILDING = frozenset({"rlpd"})


def experiment(algorithm: str, variant: str, placement: str) -> ExperimentConfig:
    penalty_on, bidirectional_on = VARIANTS[variant]
    exp = load_config(
        None,
        [
            *TINY,
            *PLACEMENTS[placement],
            f"algorithm.name={algorithm}",
            f"penalty.enabled={penalty_on}",
            f"curriculum.bidirectional={bidirectional_on}",
        ],
    )
    # The recomputation below implements exactly this reading of the penalty.
    pen = exp.penalty
    assert (pen.norm, pen.threshold, pen.reduce, pen.unused_mode) == (
        "l2",
        None,
        "sum",
        "off_reference",
    )
    return exp


def recomputed_step_penalty(
    start: dict[str, Any], end: dict[str, Any], action: Any, exp: ExperimentConfig
) -> float:
    """p_t of one step from its two infos, straight from the definitions (no package code)."""
    pen = exp.penalty
    reference = np.asarray(end["reference"], dtype=np.float64)
    aligned = reference[min(int(end["elapsed_steps"]), len(reference) - 1)]
    deviation = math.sqrt(
        float(np.sum((np.asarray(end["position"], dtype=np.float64) - aligned) ** 2))
    )
    off_reference = not bool(np.asarray(start["optimal_actions"])[int(action)])
    unused = pen.c_unused * float(off_reference)
    omega_direction = pen.omega_r if start["is_reverse"] else pen.omega_f
    return omega_direction * (pen.omega_dev * deviation + pen.omega_unused * unused)


def recomputed_rewards(
    episode: dict[str, Any], exp: ExperimentConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(raw rewards r_t, p_t) of one arrived episode, from its infos."""
    infos, actions = episode["infos"], episode["actions"]
    n = len(actions)
    raw = np.array([1.0 if infos[t + 1]["success"] else 0.0 for t in range(n)])
    p_t = np.array(
        [recomputed_step_penalty(infos[t], infos[t + 1], actions[t], exp) for t in range(n)]
    )
    return raw, p_t


def run_with_probe(exp: ExperimentConfig) -> tuple[list[dict[str, Any]], Any]:
    """Train until the learner recorded an update (≤ MAX_STEPS env steps); evaluate the policy."""
    prepare_demos(exp)  # the run loop's first step; built directly here
    algo = build_algorithm_config(exp).build_algo()
    try:
        group = algo.learner_group
        assert group.is_local is (exp.algorithm.num_learners == 0)
        install = (
            learner_probe.install_batch_recorder
            if exp.algorithm.name in BATCH_BUILDING
            else learner_probe.install
        )
        assert [r.get() for r in group.foreach_learner(install)] == [True]
        steps = 0
        records: list[dict[str, Any]] = []
        while steps < MAX_STEPS:
            result = algo.train()
            steps = result["env_runners"][metrics.RLLIB_ENV_STEPS_LIFETIME]
            (records,) = [r.get() for r in group.foreach_learner(learner_probe.records)]
            if records:
                break
        # The policy the protocol evaluates holds the learner's weights (synced after updates).
        module = algo.get_module()
        assert module is not None
        learner_weights = group.get_state()["learner"]["rl_module"][DEFAULT_MODULE_ID]
        for name, value in module.get_state().items():
            np.testing.assert_array_equal(np.asarray(value), np.asarray(learner_weights[name]))
        evaluation = evaluate_module(module, exp)
    finally:
        algo.stop()
    assert records, f"the learner never trained within {MAX_STEPS} env steps"
    return records, evaluation


def _transition_key(obs: Any, action: Any) -> bytes:
    return np.asarray(obs, np.float32).tobytes() + np.asarray(action).astype(np.int64).tobytes()


def check_batches_built_on_the_driver(
    records: list[dict[str, Any]], arrived: list[Any], exp: ExperimentConfig
) -> None:
    """BidirRLPD: every online row of every learner batch is a transition of an episode that
    reached the driver, with reward r − ρ·p_t recomputed from that episode's infos alone; each
    batch holds exactly round(demo_fraction · B) demo rows."""
    shaped = exp.penalty.enabled
    allowed: dict[bytes, list[float]] = {}
    penalties_seen, reverse_seen = [], False
    for episode in arrived:
        infos, actions = list(episode.get_infos()), episode.get_actions()
        observations = episode.get_observations()
        info = {"infos": infos, "actions": actions}
        raw, p_t = recomputed_rewards(info, exp)
        penalties_seen.append(p_t)
        reverse_seen |= bool(infos[0]["is_reverse"])
        rewards = raw - RHO * p_t if shaped else raw
        for t in range(len(actions)):
            allowed.setdefault(_transition_key(observations[t], actions[t]), []).append(
                float(rewards[t])
            )
    size = exp.algorithm.sac.train_batch_size
    n_demo = round(exp.algorithm.rlpd.demo_fraction * size)
    for record in records:
        batch = record["batch"]
        demo = batch["is_demo"] > 0.5
        assert len(demo) % size == 0
        for k in range(len(demo) // size):
            assert int(demo[k * size : (k + 1) * size].sum()) == n_demo
        for obs, action, reward in zip(
            batch[Columns.OBS][~demo],
            batch[Columns.ACTIONS][~demo],
            batch[Columns.REWARDS][~demo],
            strict=True,
        ):
            candidates = allowed.get(_transition_key(obs, action))
            assert candidates, "a learner row is no transition of an episode that arrived"
            assert min(abs(c - float(reward)) for c in candidates) < 1e-5, (reward, candidates)
    assert np.concatenate(penalties_seen).max() > 0.0
    assert reverse_seen is exp.curriculum.bidirectional


@pytest.mark.parametrize("placement", list(PLACEMENTS))
@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_learner_trains_on_exactly_the_shaped_rewards(
    ray_local: None, algorithm: str, variant: str, placement: str, monkeypatch: Any
) -> None:
    exp = experiment(algorithm, variant, placement)
    if algorithm in BATCH_BUILDING:
        from bidirpen_ray.algorithms.bidir_rlpd import bidir_rlpd

        arrived: list[Any] = []
        original = bidir_rlpd.transition_columns

        def recording(episodes: list[Any], **kwargs: Any) -> Any:
            arrived.extend(e for e in episodes if not e.get_infos()[0].get("is_demo"))
            return original(episodes, **kwargs)

        monkeypatch.setattr(bidir_rlpd, "transition_columns", recording)
        records, evaluation = run_with_probe(exp)
        assert evaluation.episodes == 3
        check_batches_built_on_the_driver(records, arrived, exp)
        return
    records, evaluation = run_with_probe(exp)
    assert evaluation.episodes == 3
    assert math.isfinite(evaluation.episode_length_mean)
    shaped = exp.penalty.enabled and algorithm != "ppo_lagrangian"
    on_policy = algorithm.startswith("ppo")
    gamma, lam = exp.algorithm.gamma, exp.algorithm.gae_lambda

    penalties_seen = []
    reverse_seen = False
    for record in records:
        episodes, batch = record["episodes"], record["batch"]
        expected, costs = [], []
        for episode in episodes:
            raw, p_t = recomputed_rewards(episode, exp)
            rewards = raw - RHO * p_t if shaped else raw
            penalties_seen.append(p_t)
            reverse_seen |= bool(episode["infos"][0]["is_reverse"])
            if on_policy:
                # The episode as the EnvRunner recorded it: unshaped rewards.
                np.testing.assert_allclose(episode["rewards"], raw, rtol=0, atol=1e-6)
                # PPO pads each episode with one bootstrap row (reward 0, masked out).
                rewards, p_t = np.append(rewards, 0.0), np.append(p_t, 0.0)
            expected.append(rewards)
            costs.append(p_t)
        want = np.concatenate(expected)
        got = batch[Columns.REWARDS].astype(np.float64)
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
        if not on_policy:
            continue
        assert batch[Columns.LOSS_MASK].sum() == sum(len(e["actions"]) for e in episodes)
        targets = compute_value_targets(
            values=batch["values"],
            rewards=want,
            terminateds=batch[Columns.TERMINATEDS],
            truncateds=batch[Columns.TRUNCATEDS],
            gamma=gamma,
            lambda_=lam,
        )
        np.testing.assert_allclose(
            batch[Postprocessing.VALUE_TARGETS], targets, rtol=1e-5, atol=1e-5
        )
        if algorithm == "ppo_lagrangian" and exp.penalty.enabled:
            cost_targets = compute_value_targets(
                values=batch["cost_values"],
                rewards=np.concatenate(costs),
                terminateds=batch[Columns.TERMINATEDS],
                truncateds=batch[Columns.TRUNCATEDS],
                gamma=gamma,
                lambda_=lam,
            )
            np.testing.assert_allclose(
                batch[COST_VALUE_TARGETS], cost_targets, rtol=1e-5, atol=1e-5
            )
        else:
            assert COST_VALUE_TARGETS not in batch

    # The checks above could fail: detours were penalised, and (bidirectional) reverse
    # episodes reached the learner.
    assert np.concatenate(penalties_seen).max() > 0.0
    assert reverse_seen is exp.curriculum.bidirectional
    if placement == "remote_env_runner" and on_policy:
        # What made the old code crash: the episodes arrived with read-only rewards.
        arrived = [e["rewards_writeable"] for r in records for e in r["episodes"]]
        assert not any(arrived), "episodes from a remote EnvRunner arrived writable"
