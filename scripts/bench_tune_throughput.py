"""Tune throughput on this machine: trials/hour with 1 vs 2 concurrent trials, and the Tune +
MLflow overhead per trial against a bare ``algo.train()`` loop (docs/benchmarks.md,
"Tune throughput").

Every trial is the same small PPO run (GridMaze-5x5-v0, ``--steps`` env steps, protocol
evaluation at the end). Measured in one run, in this order:

* ``bare``: the same experiment as a plain loop in this process (build, ``train()`` until the
  step budget, evaluate, stop), ``--trials`` times: seconds per trial;
* ``tune_1`` / ``tune_2``: an ablation of ``--trials`` trials (seeds) through
  ``bidirpen_ray.tune.runner.run_job`` with MLflow recording to a sqlite store, at most 1 / 2
  concurrent trials: wall time -> trials/hour, and per-trial overhead = wall / trials − bare
  (concurrency 1 only; with 2 the trials share 2 cores).

Usage:
    python scripts/bench_tune_throughput.py [--trials 4] [--steps 6000]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

logger = logging.getLogger("bench_tune_throughput")


def _settings(steps: int, tmp: Path, trials: int, concurrency: int) -> list[str]:
    return [
        "name=bench",
        "env.name=GridMaze-5x5-v0",
        "env.num_envs_per_env_runner=4",
        "algorithm.train_batch_size=1000",
        "algorithm.minibatch_size=250",
        "algorithm.num_epochs=4",
        f"stop.env_steps={steps}",
        "evaluation.episodes=100",
        f"tracking.tracking_uri=sqlite:///{tmp / 'mlflow.db'}",
        f"tune.storage_path={tmp / f'ray_results_{concurrency}'}",
        "ablation.algorithms=[ppo]",
        "ablation.variants=[penalty_bidirectional]",
        f"ablation.seeds={list(range(trials))}",
        f"ablation.max_concurrent_trials={concurrency}",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    os.environ.setdefault("RAY_TMPDIR", "/tmp")

    import ray

    from bidirpen_ray.config import load_config
    from bidirpen_ray.training import train
    from bidirpen_ray.tune.runner import run_job

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    logging.getLogger("ray").setLevel(logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        bare = []
        for seed in range(args.trials):
            exp = load_config(None, [*_settings(args.steps, tmp, args.trials, 1), f"seed={seed}"])
            tick = time.perf_counter()
            train(exp)
            bare.append(time.perf_counter() - tick)
            logger.info("bare trial %d: %.1f s", seed, bare[-1])
        walls = {}
        for concurrency in (1, 2):
            exp = load_config(None, _settings(args.steps, tmp, args.trials, concurrency))
            tick = time.perf_counter()
            result = run_job(exp, "ablation")
            walls[concurrency] = time.perf_counter() - tick
            assert all(t.evaluated for t in result.trials), "every trial must finish"
            logger.info(
                "tune, %d concurrent: %.1f s for %d trials",
                concurrency,
                walls[concurrency],
                args.trials,
            )
    ray.shutdown()

    bare_median = statistics.median(bare)
    out = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "trials": args.trials,
        "env_steps_per_trial": args.steps,
        "bare_seconds_per_trial_median": round(bare_median, 2),
        "tune_1_wall_s": round(walls[1], 1),
        "tune_2_wall_s": round(walls[2], 1),
        "trials_per_hour_bare": round(3600 / bare_median, 1),
        "trials_per_hour_tune_1": round(3600 * args.trials / walls[1], 1),
        "trials_per_hour_tune_2": round(3600 * args.trials / walls[2], 1),
        "tune_mlflow_overhead_s_per_trial": round(walls[1] / args.trials - bare_median, 2),
    }
    logger.info("%s", json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
