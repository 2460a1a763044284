"""Env steps per second of the batched ManiSkill env, layer by layer, as ratios in one run.

PickCube-v1, state observations, ``pd_joint_delta_pos``, sparse reward, N sub-envs in one
ManiSkill simulator (``--sim-backend gpu`` for N > 1; the CPU simulator allows N = 1). Rows, in
alternating rounds so load changes on a shared machine hit every row alike:

* ``raw``: ManiSkill's own ``ManiSkillVectorEnv`` (its SAME_STEP autoreset), random actions;
* ``adapter``: :class:`~bidirpen_ray.runtime.batched_env.BatchedManiSkillEnv` over the same
  simulator with the curriculum (λ = 0.5, reverse starts from demo states, PLR seeds) and the
  in-env penalty on every sub-env, random actions;
* ``rllib_batched``: ``EnvRunner.sample`` of the ``penalty_bidirectional`` PPO config through
  RLlib's vector entry point (``env.vectorize: batched``): the policy's forward pass and RLlib's
  connectors and episode bookkeeping included;
* ``rllib_per_env`` (CPU, N = 1 only): the same config with ``env.vectorize: per_env``, RLlib's
  own vector of one single env -- the path every CPU run used before.

Usage:
    python scripts/bench_batched_env.py                                   # CPU, one sub-env
    python scripts/bench_batched_env.py --sim-backend gpu --num-envs 256 1024 4096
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
from typing import Any

import numpy as np

logger = logging.getLogger("bench_batched_env")

TASK = "PickCube-v1"
CONTROL_MODE = "pd_joint_delta_pos"


def _overrides(demos: Path, num_envs: int, sim_backend: str, vectorize: str) -> list[str]:
    return [
        f"env.name={TASK}",
        f"env.demos={demos}",
        f"env.control_mode={CONTROL_MODE}",
        f"env.sim_backend={sim_backend}",
        f"env.num_envs_per_env_runner={num_envs}",
        f"env.vectorize={vectorize}",
        "algorithm.name=ppo",
        "algorithm.num_env_runners=0",
        "algorithm.initial_log_std=-1.6",
        "penalty.enabled=true",
        "curriculum.bidirectional=true",
        "curriculum.forward_fraction=0.5",
        "tracking.enabled=false",
    ]


def make_raw(num_envs: int, sim_backend: str) -> Any:
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    from bidirpen_ray.envs.maniskill import make_task

    base, limit = make_task(
        TASK,
        max_episode_steps=None,
        reward_mode="sparse",
        control_mode=CONTROL_MODE,
        sim_backend=sim_backend,  # type: ignore[arg-type]
        num_envs=num_envs,
    )
    from mani_skill.utils.registration import TimeLimitWrapper

    return ManiSkillVectorEnv(TimeLimitWrapper(base, limit))


def make_adapter(demos: Path, num_envs: int, sim_backend: str) -> Any:
    from bidirpen_ray.config import load_config
    from bidirpen_ray.runtime.bridge import env_config_for
    from bidirpen_ray.runtime.env_factory import make_training_vector_env

    exp = load_config(None, _overrides(demos, num_envs, sim_backend, "batched"))
    return make_training_vector_env(env_config_for(exp), num_envs)


def vector_rate(env: Any, num_envs: int, steps: int, seed: int) -> float:
    """Env steps per second of random-action vector steps (``steps`` env steps in all)."""
    import torch

    rng = np.random.default_rng(seed)
    space = env.single_action_space
    env.reset(seed=seed)
    on_device = hasattr(env, "base_env")  # ManiSkill's own vector env takes tensors
    device = env.base_env.device if on_device else None
    calls = max(1, steps // num_envs)
    tick = time.perf_counter()
    for _ in range(calls):
        actions = rng.uniform(space.low, space.high, size=(num_envs, *space.shape))
        actions = actions.astype(np.float32)
        env.step(torch.as_tensor(actions, device=device) if on_device else actions)
    if on_device and torch.cuda.is_available():
        torch.cuda.synchronize()
    return calls * num_envs / (time.perf_counter() - tick)


def rllib_rate(demos: Path, num_envs: int, sim_backend: str, vectorize: str, steps: int) -> Any:
    """An in-process EnvRunner of the config, and a function timing ``steps`` sampled steps."""
    from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner

    from bidirpen_ray.config import load_config
    from bidirpen_ray.runtime.bridge import build_algorithm_config

    exp = load_config(None, _overrides(demos, num_envs, sim_backend, vectorize))
    runner = SingleAgentEnvRunner(config=build_algorithm_config(exp))
    runner.sample(num_timesteps=max(200, num_envs * 4))

    def measure() -> float:
        tick = time.perf_counter()
        count = sum(len(e) for e in runner.sample(num_timesteps=steps))
        return count / (time.perf_counter() - tick)

    return runner, measure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sim-backend", choices=("cpu", "gpu"), default="cpu")
    parser.add_argument(
        "--num-envs", type=int, nargs="+", default=[1], help="Sub-envs (CPU: 1 only)."
    )
    parser.add_argument("--steps", type=int, default=2000, help="Env steps per measurement.")
    parser.add_argument("--rounds", type=int, default=3, help="Alternating rounds.")
    parser.add_argument("--demos", type=int, default=5, help="Demos generated for the curriculum.")
    parser.add_argument("--json", type=Path, help="Also write the results here.")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("ray.rllib").setLevel(logging.ERROR)
    import torch

    torch.set_num_threads(1)
    from bidirpen_ray.demos.motion_planning import generate_demos

    results: dict[str, Any] = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "task": TASK,
        "sim_backend": args.sim_backend,
        "rows": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        report = generate_demos(TASK, args.demos, tmp, control_mode=CONTROL_MODE)
        demos = report.converted_path
        assert demos is not None
        for num_envs in args.num_envs:
            steps = max(args.steps, num_envs * 20)
            envs = {
                "raw": make_raw(num_envs, args.sim_backend),
                "adapter": make_adapter(demos, num_envs, args.sim_backend),
            }
            runners = {
                "rllib_batched": rllib_rate(demos, num_envs, args.sim_backend, "batched", steps)
            }
            if args.sim_backend == "cpu" and num_envs == 1:
                runners["rllib_per_env"] = rllib_rate(demos, 1, "cpu", "per_env", steps)
            rates: dict[str, list[float]] = {name: [] for name in [*envs, *runners]}
            for r in range(args.rounds):
                for name, env in envs.items():
                    rates[name].append(vector_rate(env, num_envs, steps, seed=r))
                for name, (_, measure) in runners.items():
                    rates[name].append(measure())
            for env in envs.values():
                env.close()
            for runner, _ in runners.values():
                runner.stop()
            medians = {name: statistics.median(v) for name, v in rates.items()}
            raw = medians["raw"]
            results["rows"][str(num_envs)] = {
                name: {"steps_per_s": round(v, 1), "ratio_to_raw": round(v / raw, 3)}
                for name, v in medians.items()
            }
            logger.info("%d sub-envs (%s simulator)", num_envs, args.sim_backend)
            logger.info("  %-14s %12s %14s", "layer", "steps/s", "ratio to raw")
            for name, value in medians.items():
                logger.info("  %-14s %12.1f %13.1f%%", name, value, 100 * value / raw)
    logger.info("%s", json.dumps(results))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
