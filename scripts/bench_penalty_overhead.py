"""Throughput cost of penalties + bidirectional learning against stock RLlib, as ratios in one run.

For each algorithm family, two algorithms are built on the same env and hyper-parameters:

* stock: RLlib's own ``PPOConfig`` / ``SACConfig`` on the unshaped env, forward starts only;
* ours:  ``bidirpen`` in the ``penalty_bidirectional`` configuration (PPO: learner-side penalty
  connector + dual value heads; SAC: in-env penalty + policy-objective term).

Their ``train()`` calls alternate (stock, ours, stock, ours, ...) so load changes on a shared
machine hit both alike; after warm-up iterations, the seconds spent inside each iteration's
sampling and learner-update calls (wall or process CPU time, ``--clock``; not RLlib's per-call
moving-average timers, see :class:`CallSeconds`) give env steps per second of sampling time and
env steps trained per second of learner time. Reported: medians, ours/stock ratios (1.0 = no
cost; the target is ≥ 0.90) and the learn ratio of each iteration pair.

Usage:
    python scripts/bench_penalty_overhead.py [--iterations 8] [--warmup 2] [--algos ppo sac]
        [--clock wall|cpu]
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import ray
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.algorithms.sac import SACConfig
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

from bidirpen_ray.config import load_config
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.runtime.bridge import RLLIB_ENV_NAME, build_algorithm_config, env_config_for
from bidirpen_ray.runtime.demos import prepare_demos

logger = logging.getLogger("bench_penalty_overhead")

COMMON = [
    "env.name=GridMaze-8x8-v0",
    "env.num_envs_per_env_runner=8",
    "tracking.enabled=false",
    "penalty.enabled=true",
    "curriculum.bidirectional=true",
]


def stock_config(exp: ExperimentConfig) -> Any:
    """RLlib's own algorithm with the same hyper-parameters, unshaped env, forward starts."""
    baseline = exp.model_copy(deep=True)
    baseline.penalty.enabled = False
    baseline.curriculum.bidirectional = False
    algo = exp.algorithm
    if algo.name == "ppo":
        # Same network as ours (critic on its own encoder); only the dual heads differ.
        model: Any = DefaultModelConfig(
            fcnet_hiddens=list(algo.hidden_sizes), vf_share_layers=algo.vf_share_layers
        )
        config: Any = PPOConfig().training(
            lr=algo.lr,
            gamma=algo.gamma,
            lambda_=algo.gae_lambda,
            train_batch_size_per_learner=algo.train_batch_size,
            minibatch_size=algo.minibatch_size,
            num_epochs=algo.num_epochs,
            entropy_coeff=algo.entropy_coeff,
            clip_param=algo.clip_param,
        )
    else:
        from bidirpen_ray.algorithms.bidir_sac.builder import bidir_sac_config, sac_model_config

        ours_config = bidir_sac_config(exp)
        model = sac_model_config(exp)
        sac = algo.sac
        config = SACConfig().training(
            actor_lr=sac.actor_lr,
            critic_lr=sac.critic_lr,
            alpha_lr=sac.alpha_lr,
            gamma=algo.gamma,
            tau=sac.tau,
            n_step=sac.n_step,
            train_batch_size_per_learner=sac.train_batch_size,
            num_steps_sampled_before_learning_starts=sac.learning_starts,
            replay_buffer_config={
                "type": "PrioritizedEpisodeReplayBuffer",
                "capacity": sac.replay_capacity,
            },
        )
        # Iterations of the same length as BidirSAC's (100 env steps, no 1-s bound), so the
        # alternating train() calls share the machine's load alike.
        config.reporting(
            min_time_s_per_iteration=ours_config.min_time_s_per_iteration,
            min_sample_timesteps_per_iteration=ours_config.min_sample_timesteps_per_iteration,
        )
    return (
        config.environment(RLLIB_ENV_NAME, env_config=env_config_for(baseline))
        .env_runners(num_env_runners=0, num_envs_per_env_runner=exp.env.num_envs_per_env_runner)
        .learners(num_learners=0)
        .rl_module(model_config=model)
        .debugging(seed=exp.seed, log_level="ERROR")
    )


#: ``--clock`` choices: wall-clock seconds, or CPU seconds of this process (all its threads).
CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.process_time}


class CallSeconds:
    """Seconds spent inside an algorithm's sampling and learner-update calls, summed per
    ``train()`` iteration.

    Not RLlib's timers: ``timers/env_runner_sampling_timer`` and ``learner_update_timer`` are
    moving averages of one call's time, while an iteration of SAC runs several training steps
    (sample, then update) and the two algorithms do not run equally many, so steps per
    iteration over the time of one call mixes the call count into the rate. Both algorithms
    sample on the local EnvRunner and update on the local Learner (``num_env_runners=0``,
    ``num_learners=0``), i.e. in this process, so a clock around ``env_runner.sample`` and
    ``learner_group.update`` measures exactly their work; with ``time.process_time`` it also
    leaves out the time other processes held the core.
    """

    def __init__(self, algo: Any, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.sample = 0.0
        self.learn = 0.0
        self.sampled = 0
        self.trained = 0
        self._wrap(algo.env_runner, "sample", "sample")
        self._wrap(algo.learner_group, "update", "learn")

    def _wrap(self, owner: Any, method: str, field: str) -> None:
        original = getattr(owner, method)

        def timed(*args: Any, **kwargs: Any) -> Any:
            tick = self.clock()
            try:
                return original(*args, **kwargs)
            finally:
                setattr(self, field, getattr(self, field) + self.clock() - tick)

        setattr(owner, method, timed)

    def rates(self, result: dict[str, Any]) -> tuple[float, float] | None:
        """(env steps / s of sampling, env steps trained / s of learner update) since the last
        rates, or None (sums kept) while no update has run since: an iteration under load can
        end on time before SAC's first update, and then reports no learner results."""
        self.sampled += result["env_runners"]["num_env_steps_sampled"]
        learners = result.get("learners", {}).get("__all_modules__", {})
        self.trained += learners.get("num_env_steps_trained", 0)
        if self.trained == 0 or self.learn == 0.0:
            return None
        out = (self.sampled / self.sample, self.trained / self.learn)
        self.sample = self.learn = 0.0
        self.sampled = self.trained = 0
        return out


def measure(name: str, iterations: int, warmup: int, clock: str = "wall") -> dict[str, Any]:
    extra = ["algorithm.sac.learning_starts=256"] if name == "sac" else []
    exp = load_config(None, [*COMMON, f"algorithm.name={name}", *extra])
    prepare_demos(exp)  # the BFS demos of the reverse starts, made on first use
    ours = build_algorithm_config(exp).build_algo()
    stock = stock_config(exp).build_algo()
    timers = {
        label: CallSeconds(algo, CLOCKS[clock])
        for label, algo in (("stock", stock), ("ours", ours))
    }
    samples: dict[str, list[tuple[float, float]]] = {"stock": [], "ours": []}
    pairs: list[float] = []  # ours / stock learn rate of the iterations that measured both
    try:
        for i in range(warmup + iterations):
            measured = {
                label: timers[label].rates(algo.train())
                for label, algo in (("stock", stock), ("ours", ours))
            }
            if i < warmup:
                continue
            for label, rate in measured.items():
                if rate is not None:
                    samples[label].append(rate)
            if measured["stock"] is not None and measured["ours"] is not None:
                pairs.append(round(measured["ours"][1] / measured["stock"][1], 3))
    finally:
        ours.stop()
        stock.stop()
    out: dict[str, Any] = {"algorithm": name, "clock": clock}
    for label, rows in samples.items():
        out[f"{label}_sample_steps_per_s"] = statistics.median(r[0] for r in rows)
        out[f"{label}_learn_steps_per_s"] = statistics.median(r[1] for r in rows)
    out["sample_ratio"] = out["ours_sample_steps_per_s"] / out["stock_sample_steps_per_s"]
    out["learn_ratio"] = out["ours_learn_steps_per_s"] / out["stock_learn_steps_per_s"]
    # Ours against the stock iteration run right before it (iterations where both updated).
    out["learn_ratio_by_iteration"] = pairs
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=8)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--algos", nargs="+", default=["ppo", "sac"], choices=["ppo", "sac"])
    parser.add_argument("--json", action="store_true")
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="Time the sampling and update calls by wall clock or by this process's CPU "
        "seconds (steadier on a shared machine).",
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    logging.getLogger("ray.rllib").setLevel(logging.ERROR)
    results = [measure(name, args.iterations, args.warmup, args.clock) for name in args.algos]
    ray.shutdown()
    if args.json:
        logger.info(json.dumps({"machine": platform.node(), "results": results}, indent=2))
        return
    logger.info(
        "%-5s %14s %14s %7s %14s %14s %7s",
        "algo",
        "stock sample/s",
        "ours sample/s",
        "ratio",
        "stock learn/s",
        "ours learn/s",
        "ratio",
    )
    for r in results:
        logger.info(
            "%-5s %14.0f %14.0f %7.3f %14.0f %14.0f %7.3f",
            r["algorithm"],
            r["stock_sample_steps_per_s"],
            r["ours_sample_steps_per_s"],
            r["sample_ratio"],
            r["stock_learn_steps_per_s"],
            r["ours_learn_steps_per_s"],
            r["learn_ratio"],
        )
        logger.info(
            "%-5s learn ratio per iteration: %s", r["algorithm"], r["learn_ratio_by_iteration"]
        )


if __name__ == "__main__":
    main()
