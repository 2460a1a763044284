"""Benchmark the penalty core: batched functions vs. a plain loop, the per-step path, the env cost.

Three measurements, each reported as a ratio or a time taken in the same run (these machines are
shared):

1. the batched ``bidirpen_ray.penalties`` functions (numpy: the learner connector's path) on a
   ``[B, T, F]`` batch against a plain-Python loop computing the same per-step shares -- steps
   per second and the speed-up;
2. the env wrapper's per-step penalty path alone (``EpisodePenalty.step``: the step's inputs
   from its infos and p_t by the one-step functions), replayed on recorded grid-maze steps, in
   µs per step, once per unused-action mode;
3. grid-maze env steps per second with and without ``PenaltyRewardWrapper`` (random actions) --
   the share of raw throughput that remains once every step computes its penalty.

Usage:
    python scripts/bench_penalties.py [--batch 64] [--horizon 100] [--env-steps 20000]
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import time
from collections.abc import Callable
from typing import Any, TypedDict

import numpy as np

from bidirpen_ray import penalties
from bidirpen_ray.config.schema import PenaltyConfig
from bidirpen_ray.envs.penalty_wrapper import EpisodePenalty, PenaltyRewardWrapper
from bidirpen_ray.envs.registry import make_env
from bidirpen_ray.specs import PenaltySpec

logger = logging.getLogger("bench_penalties")

ENV_ID = "GridMaze-8x8-v0"


class Weights(TypedDict):
    """The four weights of ``per_step_shares`` (and of the benchmarked penalty)."""

    omega_dev: float
    omega_unused: float
    omega_f: float
    omega_r: float


WEIGHTS = Weights(omega_dev=0.7, omega_unused=0.3, omega_f=0.5, omega_r=0.5)


def penalty_spec(unused_mode: str) -> PenaltySpec:
    """The benchmarked penalty, built by the schema (which holds every default and range)."""
    return PenaltyConfig(
        rho=0.01,
        c_unused=1.0,
        norm="l2",
        threshold=None,
        reduce="sum",
        unused_mode=unused_mode,
        action_tolerance=0.1,
        **WEIGHTS,
    ).spec()


PENALTY = penalty_spec("off_reference")


def batched_shares(
    states: np.ndarray,
    reference: np.ndarray,
    actions: np.ndarray,
    optimal: np.ndarray,
    is_rev: np.ndarray,
) -> np.ndarray:
    dev = penalties.deviation_per_step(states, reference, norm="l2")
    unused = penalties.unused_action_off_reference_discrete(actions, optimal, c_unused=1.0)
    lengths = np.full(states.shape[0], states.shape[1])
    return penalties.per_step_shares(dev, unused, None, is_rev, lengths, **WEIGHTS)


def loop_shares(
    states: np.ndarray,
    reference: np.ndarray,
    actions: np.ndarray,
    optimal: np.ndarray,
    is_rev: np.ndarray,
) -> list[list[float]]:
    out = []
    for b in range(states.shape[0]):
        w_dir = WEIGHTS["omega_r"] if is_rev[b] else WEIGHTS["omega_f"]
        row = []
        for t in range(states.shape[1]):
            diff = states[b, t] - reference[b, t]
            dev = float(np.sqrt(np.sum(diff * diff)))
            unused = 0.0 if optimal[b, t, actions[b, t]] else 1.0
            row.append(w_dir * (WEIGHTS["omega_dev"] * dev + WEIGHTS["omega_unused"] * unused))
        out.append(row)
    return out


def steps_per_second(fn: Callable[[], Any], steps: int, min_seconds: float = 1.0) -> float:
    fn()  # warm-up
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return calls * steps / elapsed


def env_rate(env: Any, n_steps: int, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(8)))
        if terminated or truncated:
            env.reset()
    return n_steps / (time.perf_counter() - start)


Episode = tuple[dict[str, Any], list[tuple[float, int, dict[str, Any], bool]]]


def record_episodes(n_steps: int, seed: int = 0) -> list[Episode]:
    """Random-action grid-maze episodes of ``n_steps`` steps in all: (reset info, steps)."""
    env = make_env(ENV_ID)
    rng = np.random.default_rng(seed)
    episodes: list[Episode] = []
    _, info = env.reset(seed=seed)
    steps: list[tuple[float, int, dict[str, Any], bool]] = []
    for _ in range(n_steps):
        action = int(rng.integers(8))
        _, reward, terminated, truncated, step_info = env.step(action)
        ends = bool(terminated or truncated)
        steps.append((float(reward), action, step_info, ends))
        if ends:
            episodes.append((info, steps))
            _, info = env.reset()
            steps = []
    if steps:
        episodes.append((info, steps))
    return episodes


def penalty_step_us(episodes: list[Episode], penalty: PenaltySpec, rounds: int = 3) -> float:
    """µs per ``EpisodePenalty.step`` replayed over ``episodes`` (median of ``rounds``)."""
    episode_penalty = EpisodePenalty(penalty, discrete=True)
    n = sum(len(steps) for _, steps in episodes)
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        for reset_info, steps in episodes:
            episode_penalty.begin(reset_info)
            for reward, action, info, ends in steps:
                episode_penalty.step(reward, action, info, ends_episode=ends)
        times.append((time.perf_counter() - start) / n * 1e6)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--env-steps", type=int, default=20_000)
    parser.add_argument("--json", action="store_true", help="Print the results as JSON.")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    rng = np.random.default_rng(0)
    B, T = args.batch, args.horizon
    states = rng.normal(size=(B, T, 2))
    reference = rng.normal(size=(B, T, 2))
    actions = rng.integers(0, 8, size=(B, T))
    optimal = rng.random((B, T, 8)) < 0.3
    is_rev = rng.random(B) < 0.5

    ref = np.array(loop_shares(states, reference, actions, optimal, is_rev))
    np.testing.assert_allclose(batched_shares(states, reference, actions, optimal, is_rev), ref)

    steps = B * T
    loop = steps_per_second(lambda: loop_shares(states, reference, actions, optimal, is_rev), steps)
    np_rate = steps_per_second(
        lambda: batched_shares(states, reference, actions, optimal, is_rev), steps
    )

    recorded = record_episodes(args.env_steps // 4)
    step_us = {
        mode: penalty_step_us(recorded, penalty_spec(mode))
        for mode in ("off_reference", "coverage")
    }

    raw_env = make_env(ENV_ID)
    shaped_env = PenaltyRewardWrapper(make_env(ENV_ID), PENALTY)
    # Interleave the two env measurements so load changes hit both alike.
    raw_rates, shaped_rates = [], []
    for repeat in range(3):
        raw_rates.append(env_rate(raw_env, args.env_steps // 3, seed=repeat))
        shaped_rates.append(env_rate(shaped_env, args.env_steps // 3, seed=repeat))
    raw, shaped = float(np.median(raw_rates)), float(np.median(shaped_rates))

    results = {
        "machine": f"{platform.node()} {platform.processor() or platform.machine()}",
        "batch": [B, T],
        "loop_steps_per_s": loop,
        "numpy_steps_per_s": np_rate,
        "numpy_speedup_vs_loop": np_rate / loop,
        "penalty_step_us_off_reference": step_us["off_reference"],
        "penalty_step_us_coverage": step_us["coverage"],
        "env_raw_steps_per_s": raw,
        "env_shaped_steps_per_s": shaped,
        "env_shaped_over_raw": shaped / raw,
    }
    if args.json:
        logger.info(json.dumps(results, indent=2))
        return
    logger.info("penalty per-step shares, batch [B=%d, T=%d, F=2]:", B, T)
    logger.info("  plain loop   %12.0f steps/s", loop)
    logger.info("  numpy        %12.0f steps/s  (%.1fx loop)", np_rate, np_rate / loop)
    logger.info("env wrapper's penalty path (EpisodePenalty.step), replayed grid-maze steps:")
    for mode, us in step_us.items():
        logger.info("  %-13s %8.1f µs/step", mode, us)
    logger.info("%s env, random actions, %d steps:", ENV_ID, args.env_steps)
    logger.info("  raw          %12.0f steps/s", raw)
    logger.info("  + penalty    %12.0f steps/s  (%.1f %% of raw)", shaped, 100 * shaped / raw)


if __name__ == "__main__":
    main()
