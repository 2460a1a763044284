"""In-env penalty shaping on the grid maze: r'_t = r_t − ρ · p_t with Σ_t p_t = P_total (§IV)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from bidirpen_ray import penalties
from bidirpen_ray.config import load_config
from bidirpen_ray.config.schema import PenaltyConfig
from bidirpen_ray.envs.grid_paths import ACTION_INDEX
from bidirpen_ray.envs.penalty_wrapper import PenaltyRewardWrapper
from bidirpen_ray.envs.registry import make_env
from bidirpen_ray.runtime.bridge import env_config_for
from bidirpen_ray.runtime.env_factory import make_training_env

# Built by the schema, which holds every default and range check.
PENALTY = PenaltyConfig(
    rho=0.5,
    omega_f=0.6,
    omega_r=0.4,
    omega_dev=0.7,
    omega_unused=0.3,
    c_unused=5.0,
    norm="squared",
    threshold=None,
    reduce="sum",
    unused_mode="off_reference",
    action_tolerance=0.1,
).spec()


def rollout(
    env: Any, actions: list[int], direction: str = "forward"
) -> tuple[list[dict[str, Any]], list[float]]:
    _, info = env.reset(seed=0, options={"direction": direction})
    infos, rewards = [info], []
    for action in actions:
        _, reward, terminated, truncated, info = env.step(action)
        infos.append(info)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    return infos, rewards


def shaped_open5(**overrides: Any) -> PenaltyRewardWrapper:
    return PenaltyRewardWrapper(
        make_env("GridMaze-5x5-v0"), PENALTY.model_copy(update=dict(**overrides))
    )


def test_optimal_episode_costs_nothing() -> None:
    env = shaped_open5()
    down_right = ACTION_INDEX["down_right"]
    infos, rewards = rollout(env, [down_right] * 4)
    assert rewards == [0.0, 0.0, 0.0, 1.0]
    assert all(info["penalty"] == 0.0 for info in infos[1:])
    assert infos[-1]["raw_reward"] == 1.0


def test_paper_example_path_matches_offline_penalty_functions() -> None:
    """The §III.D detour (1,1)→(2,1)→(3,2)→(4,3)→… against the diagonal reference."""
    env = shaped_open5()
    actions = [ACTION_INDEX[name] for name in ("down", "down_right", "down_right", "right", "down")]
    infos, rewards = rollout(env, actions)
    steps = infos[1:]
    positions = np.array([info["position"] for info in steps], dtype=float)
    reference = env.unwrapped.reference_trajectory().astype(float)  # type: ignore[attr-defined]
    aligned = reference[np.minimum(np.arange(1, len(steps) + 1), len(reference) - 1)]
    dev = penalties.deviation_per_step(positions[None], aligned[None])
    optimal = np.array([info["optimal_actions"] for info in infos[:-1]])
    unused = penalties.unused_action_off_reference_discrete(
        np.array([actions[: len(steps)]]), optimal[None], c_unused=PENALTY.c_unused
    )
    expected = penalties.per_step_shares(
        dev,
        unused,
        None,
        np.array([False]),
        np.array([len(steps)]),
        omega_dev=0.7,
        omega_unused=0.3,
        omega_f=0.6,
        omega_r=0.4,
    )[0]
    got = np.array([info["penalty"] for info in steps])
    np.testing.assert_allclose(got, expected)
    # The detour's three off-diagonal cells are one cell away each: P_dev = 3 (paper §III.D).
    assert sum(info["penalty_dev"] for info in steps[:3]) == pytest.approx(3.0)
    raw = np.array([info["raw_reward"] for info in steps])
    np.testing.assert_allclose(rewards, raw - PENALTY.rho * got)


def test_reverse_episodes_use_omega_r() -> None:
    env = shaped_open5()
    up_left_forward = ACTION_INDEX["up"]  # a non-optimal first move in reverse (inverted: down)
    infos, _ = rollout(env, [up_left_forward], direction="reverse")
    info = infos[1]
    assert info["is_reverse"]
    per_direction = 0.7 * info["penalty_dev"] + 0.3 * info["penalty_unused"]
    assert info["penalty"] == pytest.approx(0.4 * per_direction)
    assert info["penalty"] > 0


def test_coverage_mode_lands_on_the_last_step() -> None:
    env = shaped_open5(unused_mode="coverage", omega_dev=0.0)
    down_right = ACTION_INDEX["down_right"]
    infos, _ = rollout(env, [down_right] * 4)
    unused = [info["penalty_unused"] for info in infos[1:]]
    assert unused[:-1] == [0.0, 0.0, 0.0]
    assert unused[-1] == pytest.approx(5.0 * 7)  # 7 of the 8 moves never taken


def test_mean_reduce_lands_the_episode_mean_on_the_last_step() -> None:
    names = ("down", "down_right", "down_right", "right", "down", "right")  # ends on the goal
    actions = [ACTION_INDEX[name] for name in names]
    summed, _ = rollout(shaped_open5(unused_mode="none"), actions)
    per_step = [info["penalty_dev"] for info in summed[1:]]
    assert per_step == [1.0, 1.0, 1.0, 2.0, 1.0, 0.0]
    infos, _ = rollout(shaped_open5(reduce="mean", unused_mode="none"), actions)
    devs = [info["penalty_dev"] for info in infos[1:]]
    assert infos[-1]["success"]
    assert devs[:-1] == [0.0] * (len(devs) - 1)
    assert devs[-1] == pytest.approx(sum(per_step) / len(per_step))


def test_threshold_ignores_small_deviations() -> None:
    names = ("down", "down_right", "down_right", "right", "down", "right")
    actions = [ACTION_INDEX[name] for name in names]
    # L2 distances per step: 1, 1, 1, √2, 1, 0 (squared: 1, 1, 1, 2, 1, 0).
    infos, _ = rollout(shaped_open5(threshold=1.0, unused_mode="none"), actions)
    assert [info["penalty_dev"] for info in infos[1:]] == [0.0, 0.0, 0.0, 2.0, 0.0, 0.0]
    infos, _ = rollout(shaped_open5(threshold=1.5, unused_mode="none"), actions)
    assert all(info["penalty"] == 0.0 for info in infos[1:])


def test_factory_wraps_off_policy_envs_only_when_the_penalty_is_on() -> None:
    def env_for(*overrides: str) -> object:
        return make_training_env(env_config_for(load_config(None, list(overrides))))

    assert not isinstance(env_for("algorithm.name=sac"), PenaltyRewardWrapper)
    assert isinstance(env_for("algorithm.name=sac", "penalty.enabled=true"), PenaltyRewardWrapper)
    # On-policy algorithms compute the penalty on the learner from whole episodes.
    assert not isinstance(env_for("penalty.enabled=true"), PenaltyRewardWrapper)


def test_evaluation_env_is_forward_and_unshaped() -> None:
    exp = load_config(
        None, ["algorithm.name=sac", "penalty.enabled=true", "curriculum.bidirectional=true"]
    )
    assert env_config_for(exp)["penalty"] is not None
    env_config = env_config_for(exp, evaluation=True)
    assert env_config["penalty"] is None
    # Reverse starts come from the curriculum wrapper (λ = forward_fraction), never in evaluation.
    assert env_config["curriculum"] is None
    assert "reverse_probability" not in env_config["env_kwargs"]
    train_config = env_config_for(exp)
    assert train_config["curriculum"].forward_fraction == pytest.approx(0.5)
    assert "reverse_probability" not in train_config["env_kwargs"]
