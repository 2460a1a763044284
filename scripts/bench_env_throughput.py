"""ManiSkill3 env throughput through each layer of this project, as ratios in one run.

PickCube-v1 on the CPU simulator, state observations, ``pd_joint_delta_pos``, sparse reward,
random actions unless noted. Measured, in alternating rounds so load changes on a shared machine
hit every layer alike:

* ``raw``: ManiSkill's own stack, ``gym.make`` + ``CPUGymWrapper`` (one process);
* ``adapter``: :class:`~bidirpen_ray.envs.maniskill.ManiSkillEnv` (numpy, info contract, φ(s));
* ``curriculum``: the adapter under :class:`CurriculumResetWrapper` with λ = 0.5 (reverse resets
  to demo states, forward PLR seeds, references and tags in every info);
* ``PATH_RxE``: ``EnvRunner.sample`` of the ``penalty_bidirectional`` PPO config on the
  curriculum env through the connector path PATH (``rllib``: RLlib's default pipelines;
  ``lean``: :mod:`bidirpen_ray.runtime.sampling_path`), with R remote EnvRunners of E envs
  each, or R = 0: the local EnvRunner, sampling in this process beside the rows above (policy
  forward pass and connectors included; each runner is one process, so per core = total / R).

Plus demo generation by motion planning (demos per minute, planning + recording).
Targets: curriculum wrapper + RLlib sampling ≥ 85 % of the raw rate per core (the runs toward it:
docs/experiments/2026-12-12-maniskill-sampling-throughput.md).

A second measure, for the rows that sample in this process: the **simulator share**, the part of
each measurement's time spent inside ManiSkill's own CPU stack (``CPUGymWrapper.step`` /
``reset``, the calls the ``raw`` row makes), timed per call in the same steps. The ratio of rates
compares rows that step different episodes (uniform random actions against the policy's
samples, forward against reverse starts), whose simulator cost differs by contacts; the share
divides the same steps' simulator time by their total, so it is what the row would keep of a
raw loop doing exactly its simulation. Everything outside those calls counts as overhead: our
adapter and curriculum (demo-state restores included), RLlib's connectors, forward pass and
episodes. The ``raw`` row's own share shows the cost of its loop.

Usage:
    python scripts/bench_env_throughput.py [--steps 3000] [--rounds 3] [--demos 5]
        [--layouts 0x1,0x4,0x8,2x4] [--paths rllib,lean]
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
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger("bench_env_throughput")

TASK = "PickCube-v1"
#: (remote EnvRunners, envs per EnvRunner) of the RLlib measurements; 0 runners: the local one.
RLLIB_LAYOUTS = ((0, 1), (0, 4), (0, 8), (2, 4))
CONTROL_MODE = "pd_joint_delta_pos"


#: ``--clock`` choices: wall-clock seconds, or CPU seconds of this process (all its threads).
#: On a shared machine the CPU clock leaves out the time other processes held the core, so rows
#: measured in this process compare even under load; remote EnvRunners need the wall clock.
CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.process_time}


def _run_random(env: Any, steps: int, seed: int, clock: Callable[[], float]) -> tuple[float, float]:
    """Steps per second of ``steps`` random-action steps, resetting at episode ends, and the
    measurement's seconds."""
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    env.reset(seed=seed)
    tick = clock()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(low, high).astype(np.float32))
        if terminated or truncated:
            env.reset()
    seconds = clock() - tick
    return steps / seconds, seconds


def make_raw() -> Any:
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    env = gym.make(
        TASK,
        obs_mode="state",
        control_mode=CONTROL_MODE,
        reward_mode="none",
        sim_backend="cpu",
        render_backend="cpu",
    )
    return CPUGymWrapper(env)


class SimulatorClock:
    """Seconds spent inside ManiSkill's ``CPUGymWrapper.step`` / ``reset`` of wrapped envs."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.seconds = 0.0

    def wrap(self, env: Any) -> Any:
        """``env`` (a ``CPUGymWrapper``) with its ``step`` and ``reset`` timed into this clock."""
        clock, timer = self.clock, self

        def timed(method: Callable[..., Any]) -> Callable[..., Any]:
            def call(*args: Any, **kwargs: Any) -> Any:
                tick = clock()
                try:
                    return method(*args, **kwargs)
                finally:
                    timer.seconds += clock() - tick

            return call

        env.step = timed(env.step)
        env.reset = timed(env.reset)
        return env

    def take(self) -> float:
        """The seconds counted since the last call."""
        seconds, self.seconds = self.seconds, 0.0
        return seconds


def attach_simulator_clock(algo: Any, clock: SimulatorClock) -> int:
    """Time the ManiSkill stack of every sub-env of ``algo``'s local EnvRunner (per-env path:
    each sub-env's :class:`~bidirpen_ray.envs.maniskill.ManiSkillEnv` holds a
    ``CPUGymWrapper`` as ``_env``). Returns the number of sub-envs timed."""
    from bidirpen_ray.envs.maniskill import ManiSkillEnv

    timed = 0
    for sub_env in getattr(algo.env_runner.env.unwrapped, "envs", []):
        adapter = sub_env.unwrapped
        if isinstance(adapter, ManiSkillEnv):
            clock.wrap(adapter._env)
            timed += 1
    return timed


def make_adapter() -> Any:
    from bidirpen_ray.envs.maniskill import ManiSkillEnv

    return ManiSkillEnv(TASK, control_mode=CONTROL_MODE)


def curriculum_settings(demos: Path) -> Any:
    """The schema's default curriculum (λ = 0.5, bidirectional) over ``demos``."""
    from bidirpen_ray.config import load_config
    from bidirpen_ray.config.specs import curriculum_spec_for as spec_of

    exp = load_config(
        None, [f"env.name={TASK}", f"env.demos={demos}", "curriculum.bidirectional=true"]
    )
    return spec_of(exp)


def make_curriculum(demos: Path) -> Any:
    from bidirpen_ray.curriculum.reset_wrapper import CurriculumResetWrapper

    return CurriculumResetWrapper(make_adapter(), curriculum_settings(demos))


def build_sampler(demos: Path, runners: int, envs: int, path: str) -> Any:
    """The ``penalty_bidirectional`` PPO algorithm of one RLlib row, its runners warmed up.

    ``runners`` 0 samples in this process (the driver's local EnvRunner, so the row shares the
    raw rows' process and core); R > 0 builds R remote EnvRunners. ``path``: the
    ``algorithm.sampling_connectors`` value (``rllib`` default pipelines or ``lean``).
    """
    from bidirpen_ray.config import load_config
    from bidirpen_ray.runtime.bridge import build_algorithm_config

    exp = load_config(
        None,
        [
            f"env.name={TASK}",
            f"env.demos={demos}",
            f"env.control_mode={CONTROL_MODE}",
            f"env.num_envs_per_env_runner={envs}",
            "penalty.enabled=true",
            "curriculum.bidirectional=true",
            f"algorithm.num_env_runners={runners}",
            f"algorithm.sampling_connectors={path}",
            "algorithm.initial_log_std=-1.6",
            "tracking.enabled=false",
        ],
    )
    return build_algorithm_config(exp).build_algo()


def sample_steps(
    algo: Any, runners: int, steps: int, clock: Callable[[], float] = time.perf_counter
) -> tuple[float, float]:
    """Env steps per second of one ``EnvRunner.sample`` of ``steps`` (summed over runners), and
    the measurement's seconds."""
    tick = clock()
    if runners == 0:
        count = sum(len(e) for e in algo.env_runner.sample(num_timesteps=steps))
    else:
        per_runner = steps // runners
        count = sum(
            algo.env_runner_group.foreach_env_runner(
                lambda er: sum(len(e) for e in er.sample(num_timesteps=per_runner)),
                local_env_runner=False,
            )
        )
    seconds = clock() - tick
    return count / seconds, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=3000, help="Steps per measurement.")
    parser.add_argument("--rounds", type=int, default=3, help="Alternating rounds.")
    parser.add_argument("--demos", type=int, default=5, help="Demos generated for the rate.")
    parser.add_argument("--json", type=Path, help="Also write the results here.")
    parser.add_argument(
        "--layouts",
        default=",".join(f"{r}x{e}" for r, e in RLLIB_LAYOUTS),
        help="RLlib layouts RxE (R remote EnvRunners of E envs; R = 0: sampled in this "
        "process), comma-separated.",
    )
    parser.add_argument(
        "--paths",
        default="rllib,lean",
        help="algorithm.sampling_connectors values measured per layout: rllib, lean.",
    )
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="Time rows by wall clock or by this process's CPU seconds (in-process rows only).",
    )
    args = parser.parse_args()
    layouts = [tuple(int(n) for n in item.split("x")) for item in args.layouts.split(",")]
    if args.clock == "cpu" and any(runners > 0 for runners, _ in layouts):
        parser.error("--clock cpu times this process only: use layouts 0xE (local EnvRunner)")
    clock = CLOCKS[args.clock]
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    import torch

    torch.set_num_threads(1)
    from bidirpen_ray.demos.motion_planning import generate_demos

    with tempfile.TemporaryDirectory() as tmp:
        tick = time.perf_counter()
        report = generate_demos(TASK, args.demos, tmp, control_mode=CONTROL_MODE)
        generation_seconds = time.perf_counter() - tick
        demos = report.converted_path
        assert demos is not None

        import ray

        os.environ.setdefault("RAY_TMPDIR", "/tmp")
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
        logging.getLogger("ray.rllib").setLevel(logging.ERROR)
        envs = {"raw": make_raw(), "adapter": make_adapter(), "curriculum": make_curriculum(demos)}
        sim_clocks = {name: SimulatorClock(clock) for name in envs}
        sim_clocks["raw"].wrap(envs["raw"])
        sim_clocks["adapter"].wrap(envs["adapter"]._env)
        sim_clocks["curriculum"].wrap(envs["curriculum"].unwrapped._env)
        samplers = {
            f"{path}_{runners}x{count}": (runners, build_sampler(demos, runners, count, path))
            for runners, count in layouts
            for path in args.paths.split(",")
        }
        for name, (runners, algo) in samplers.items():
            if runners == 0:
                sim_clocks[name] = SimulatorClock(clock)
                timed = attach_simulator_clock(algo, sim_clocks[name])
                if timed != algo.config.num_envs_per_env_runner:
                    raise RuntimeError(f"{name}: not every sub-env's ManiSkill stack was timed")
            sample_steps(algo, runners, 200)  # warm-up
        rates: dict[str, list[float]] = {name: [] for name in [*envs, *samplers]}
        shares: dict[str, list[float]] = {name: [] for name in sim_clocks}
        for env in envs.values():
            _run_random(env, 200, seed=1000, clock=clock)  # warm-up, as for the samplers
        for sim_clock in sim_clocks.values():
            sim_clock.take()
        try:
            # Every round measures every row once, so load changes hit them alike.
            for r in range(args.rounds):
                for name, env in envs.items():
                    rate, seconds = _run_random(env, args.steps, seed=r, clock=clock)
                    rates[name].append(rate)
                    shares[name].append(sim_clocks[name].take() / seconds)
                for name, (runners, algo) in samplers.items():
                    rate, seconds = sample_steps(algo, runners, args.steps, clock)
                    rates[name].append(rate)
                    if name in sim_clocks:
                        shares[name].append(sim_clocks[name].take() / seconds)
        finally:
            for env in envs.values():
                env.close()
            for _, algo in samplers.values():
                algo.stop()
            ray.shutdown()

    medians = {name: statistics.median(values) for name, values in rates.items()}
    raw = medians["raw"]

    def cores(name: str) -> int:
        return max(int(name.split("_")[1].split("x")[0]), 1) if "_" in name else 1

    def per_core(name: str) -> float:
        return medians[name] / (cores(name) * raw)

    # Each round steps other episodes (seeded per round, or the policy's own samples), and a
    # PickCube step's cost depends on its contacts, so one row's rounds spread ±10-15 % even on
    # an idle machine; the ratio to raw within each round pairs every row with the raw
    # measurement of its own round, a second steadier statistic next to the ratio of medians.
    paired = {
        name: statistics.median(
            v / (cores(name) * r) for v, r in zip(values, rates["raw"], strict=True)
        )
        for name, values in rates.items()
    }

    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "task": TASK,
        "clock": args.clock,
        "steps_per_s": {k: round(v, 1) for k, v in medians.items()},
        "steps_per_s_by_round": {k: [round(x, 1) for x in v] for k, v in rates.items()},
        "ratio_to_raw_per_core": {name: round(per_core(name), 3) for name in medians},
        "median_of_round_ratios_per_core": {name: round(v, 3) for name, v in paired.items()},
        "simulator_share": {name: round(statistics.median(v), 3) for name, v in shares.items()},
        "simulator_share_by_round": {k: [round(x, 3) for x in v] for k, v in shares.items()},
        "demo_generation": {
            "demos": len(report.saved_seeds),
            "failed_plans": len(report.failed_seeds),
            "planning_seconds": round(report.seconds, 2),
            "conversion_seconds": round(report.conversion_seconds, 2),
            "demos_per_minute_planning": round(report.demos_per_minute, 1),
            "demos_per_minute_with_conversion": round(
                60 * len(report.saved_seeds) / generation_seconds, 1
            ),
        },
    }
    logger.info(
        "%-12s %12s %14s %18s %16s",
        "layer",
        "steps/s",
        "ratio to raw",
        "per-round ratio",
        "simulator share",
    )
    for name, value in medians.items():
        share = result["simulator_share"].get(name)
        logger.info(
            "%-12s %12.1f %13.1f%% %17.1f%% %16s",
            name,
            value,
            100 * per_core(name),
            100 * paired[name],
            "-" if share is None else f"{100 * share:.1f}%",
        )
    logger.info(
        "(PATH_RxE: connector path, R remote EnvRunners (0: in this process) x E envs each, "
        "steps/s summed; ratio per core: of the medians, and the median of each round's ratio; "
        "simulator share: median over rounds of the time inside ManiSkill's CPUGymWrapper "
        "step/reset over the measurement's time, same steps)"
    )
    gen = result["demo_generation"]
    logger.info(
        "demo generation: %d demos, %d failed plans, %.1f demos/min planning, %.1f with conversion",
        gen["demos"],
        gen["failed_plans"],
        gen["demos_per_minute_planning"],
        gen["demos_per_minute_with_conversion"],
    )
    logger.info("%s", json.dumps(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
