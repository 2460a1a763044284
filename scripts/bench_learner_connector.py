"""Time BidirPPO's learner connector on local (writable) and remote (read-only) episodes.

Episodes that reach a learner through Ray's object store (remote EnvRunners, a remote learner) hold
read-only numpy arrays; the penalty connector writes shaped rewards into them (docs/method.md,
"Where the penalty is computed": the penalty reaches GAE through the episodes). This script samples
real episodes once, then times, alternating in one run:

* ``local``: the learner connector on writable copies of the episodes (what the driver-side
  EnvRunner hands a local learner);
* ``remote``: the same on copies that went through ``ray.put`` / ``ray.get`` (read-only arrays,
  what a remote EnvRunner or a remote learner sees);
* ``stock``: the pipeline without the penalty piece, on writable copies (RLlib's own PPO pieces).

Each timed call gets fresh copies (the connector marks an episode as shaped); copying is outside
the timer. Printed: median milliseconds per call and the ratios remote / local and local / stock.
A case that raises is reported with its error instead of a time.

Usage:
    python scripts/bench_learner_connector.py [--repeats 30] [--batch 2000]
"""

from __future__ import annotations

import argparse
import copy
import logging
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import ray

from bidirpen_ray.config import load_config
from bidirpen_ray.connectors import PenaltyRewardShaping
from bidirpen_ray.runtime.bridge import build_algorithm_config
from bidirpen_ray.runtime.demos import prepare_demos

logger = logging.getLogger("bench_learner_connector")


def cpu_model() -> str:
    """The processor's model name (``/proc/cpuinfo``), else the platform's machine type."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def sample_episodes(algo: Any, batch: int) -> list[Any]:
    """At least ``batch`` env steps of episodes from the driver's EnvRunner, numpy'd."""
    episodes: list[Any] = []
    steps = 0
    while steps < batch:
        chunk = algo.env_runner.sample(num_timesteps=batch - steps, random_actions=False)
        episodes.extend(chunk)
        steps += sum(len(ep) for ep in chunk)
    for ep in episodes:
        ep.to_numpy()
    return episodes


def timed(call: Callable[[list[Any]], Any], make: Callable[[], list[Any]], repeats: int) -> Any:
    """Median seconds of ``call(make())`` over ``repeats``, or the error it raised."""
    seconds = []
    for _ in range(repeats):
        episodes = make()
        tick = time.perf_counter()
        try:
            call(episodes)
        except Exception as err:  # reported, not raised: the pre-fix code fails here
            return f"{type(err).__name__}: {err}"
        seconds.append(time.perf_counter() - tick)
    return statistics.median(seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--batch", type=int, default=2000, help="env steps per learner batch")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    logging.getLogger("ray.rllib").setLevel(logging.ERROR)
    exp = load_config(
        None,
        [
            "env.name=GridMaze-8x8-v0",
            "env.num_envs_per_env_runner=8",
            f"algorithm.train_batch_size={args.batch}",
            "penalty.enabled=true",
            "curriculum.bidirectional=true",
            "tracking.enabled=false",
        ],
    )
    prepare_demos(exp)  # the BFS demos of the reverse starts, made on first use
    algo = build_algorithm_config(exp).build_algo()
    try:
        learner = algo.learner_group._learner
        pipeline = learner._learner_connector
        episodes = sample_episodes(algo, args.batch)
        stock = copy.deepcopy(pipeline)
        stock.remove(PenaltyRewardShaping.__name__)

        def run(connector: Any) -> Callable[[list[Any]], Any]:
            return lambda eps: connector(
                rl_module=learner.module, batch={}, episodes=eps, metrics=learner.metrics
            )

        def local() -> list[Any]:
            return copy.deepcopy(episodes)

        def remote() -> list[Any]:
            return list(ray.get(ray.put(episodes)))

        results: dict[str, list[Any]] = {"local": [], "remote": [], "stock": []}
        # Alternate the cases in rounds so load changes hit all three alike.
        rounds = 5
        for _ in range(rounds):
            per_round = max(1, args.repeats // rounds)
            results["local"].append(timed(run(pipeline), local, per_round))
            results["remote"].append(timed(run(pipeline), remote, per_round))
            results["stock"].append(timed(run(stock), local, per_round))
    finally:
        algo.stop()
        ray.shutdown()

    logger.info(
        "%s, %d episodes, %d env steps per call, %d calls per case",
        cpu_model(),
        len(episodes),
        sum(len(ep) for ep in episodes),
        args.repeats,
    )
    medians: dict[str, float | None] = {}
    for name, values in results.items():
        errors = [v for v in values if isinstance(v, str)]
        if errors:
            medians[name] = None
            logger.info("%-7s failed: %s", name, errors[0])
        else:
            medians[name] = statistics.median(values)
            logger.info("%-7s %8.2f ms per call", name, 1000 * medians[name])
    if medians["remote"] is not None and medians["local"] is not None:
        logger.info("remote / local = %.3f", medians["remote"] / medians["local"])
    if medians["local"] is not None and medians["stock"] is not None:
        logger.info("local / stock  = %.3f", medians["local"] / medians["stock"])


if __name__ == "__main__":
    main()
