"""Train one agent and evaluate it by the experiment protocol (DESIGN.md "Experiment protocol").

:func:`train` drives ``Algorithm.train()`` until the configured number of env steps, reporting
each iteration to an optional callback (the CLI draws its progress bar from it), then evaluates
the final policy on fresh episodes from the task's ordinary initial distribution with the
deterministic policy.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import ray
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.rl_module import RLModule

from bidirpen_ray import metrics
from bidirpen_ray.config.bridge import build_algorithm_config, env_config_for
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.curriculum.callback import CURRICULUM_KEY
from bidirpen_ray.demos.cache import ensure_demos
from bidirpen_ray.envs.factory import make_training_env

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class IterationReport:
    """What one ``Algorithm.train()`` call achieved (a row of the learning curve)."""

    iteration: int
    env_steps: int
    episode_return_mean: float
    success_rate: float
    seconds: float
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class EvaluationResult:
    """The protocol's evaluation: success-at-end over ``episodes`` deterministic episodes."""

    episodes: int
    success_rate: float
    return_mean: float
    episode_length_mean: float

    def as_metrics(self) -> dict[str, float]:
        return {
            metrics.EVAL_SUCCESS_RATE: self.success_rate,
            metrics.EVAL_RETURN_MEAN: self.return_mean,
            metrics.EVAL_EPISODE_LENGTH_MEAN: self.episode_length_mean,
            metrics.EVAL_EPISODES: float(self.episodes),
        }


@dataclass(frozen=True)
class TrainResult:
    """Learning curve, final evaluation and wall time of one training run."""

    history: list[IterationReport]
    evaluation: EvaluationResult
    wall_seconds: float


def ensure_ray(num_cpus: int | None = None) -> None:
    """Start a local Ray instance unless one is already up (local mode = a 2-core laptop).

    Ray's own log level follows this package's logger, so a quiet CLI run stays quiet.
    """
    if not ray.is_initialized():
        quiet = not logger.isEnabledFor(logging.INFO)
        ray.init(
            num_cpus=num_cpus,
            include_dashboard=False,
            log_to_driver=False,
            logging_level=logging.ERROR if quiet else logging.INFO,
        )
        if quiet:
            # RLlib's loggers are configured at import, apart from ray.init's level.
            logging.getLogger("ray.rllib").setLevel(logging.ERROR)


def train(
    exp: ExperimentConfig,
    on_iteration: Callable[[IterationReport], None] | None = None,
) -> TrainResult:
    """Train ``exp`` until ``exp.stop`` and evaluate the final policy.

    Args:
        exp: A validated experiment.
        on_iteration: Called after every training iteration (progress reporting).
    """
    start = time.perf_counter()
    if env_config_for(exp)[CURRICULUM_KEY]:
        # Demos are made (or validated) on the driver before any EnvRunner needs them.
        ensure_demos(exp)
    ensure_ray()
    algo = build_algorithm_config(exp).build_algo()
    history: list[IterationReport] = []
    try:
        while True:
            tick = time.perf_counter()
            result = algo.train()
            report = iteration_report(len(history) + 1, result, time.perf_counter() - tick)
            history.append(report)
            if on_iteration is not None:
                on_iteration(report)
            if report.env_steps >= exp.stop.env_steps:
                break
            if exp.stop.iterations is not None and report.iteration >= exp.stop.iterations:
                break
        module = algo.get_module()
        if module is None:
            raise RuntimeError("the algorithm has no default RLModule to evaluate")
        evaluation = evaluate_module(module, exp)
    finally:
        algo.stop()
    return TrainResult(history, evaluation, time.perf_counter() - start)


def _flatten_numbers(data: dict[str, Any], prefix: str) -> dict[str, float]:
    flat: dict[str, float] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat.update(_flatten_numbers(value, f"{prefix}{key}/"))
        elif (
            isinstance(value, int | float | np.floating)
            and not isinstance(value, bool)
            and "throughput" not in key
            and not key.startswith("num_")
        ):
            flat[f"{prefix}{key}"] = float(value)
    return flat


def iteration_report(iteration: int, result: dict[str, Any], seconds: float) -> IterationReport:
    runners = result.get(metrics.ENV_RUNNERS, {})
    flat = {
        **_flatten_numbers(runners, f"{metrics.ENV_RUNNERS}/"),
        **_flatten_numbers(result.get(metrics.LEARNERS, {}), f"{metrics.LEARNERS}/"),
    }
    return IterationReport(
        iteration=iteration,
        env_steps=int(runners.get(metrics.RLLIB_ENV_STEPS_LIFETIME, 0)),
        episode_return_mean=float(runners.get(metrics.RLLIB_EPISODE_RETURN_MEAN, float("nan"))),
        success_rate=float(runners.get(metrics.SUCCESS_RATE, float("nan"))),
        seconds=seconds,
        metrics=flat,
    )


def evaluate_module(
    module: RLModule, exp: ExperimentConfig, episodes: int | None = None
) -> EvaluationResult:
    """Run the protocol's evaluation episodes with ``module`` in this process.

    Forward starts from the ordinary initial distribution (no reverse starts, no penalty shaping),
    reset seeds ``exp.evaluation.seed + i``, actions from the module's inference distribution
    (its deterministic mode unless ``exp.evaluation.deterministic`` is off). Success is read from
    the last step's ``success`` info (success-at-end).
    """
    n_episodes = episodes or exp.evaluation.episodes
    env_config = env_config_for(exp, evaluation=True)
    env = make_training_env(env_config)
    dist_cls = module.get_inference_action_dist_cls()
    rng_seed = exp.evaluation.seed
    successes, returns, lengths = [], [], []
    try:
        for episode in range(n_episodes):
            obs, info = env.reset(seed=rng_seed + episode)
            done, total, steps = False, 0.0, 0
            while not done:
                with torch.no_grad():
                    out = module.forward_inference({Columns.OBS: torch.as_tensor(obs[None])})
                dist = dist_cls.from_logits(out[Columns.ACTION_DIST_INPUTS])
                if exp.evaluation.deterministic:
                    dist = dist.to_deterministic()
                action = np.asarray(torch.as_tensor(dist.sample())[0].cpu())
                obs, reward, terminated, truncated, info = env.step(action)
                total += float(reward)
                steps += 1
                done = terminated or truncated
            successes.append(float(bool(info.get("success", False))))
            returns.append(total)
            lengths.append(steps)
    finally:
        env.close()
    return EvaluationResult(
        episodes=n_episodes,
        success_rate=float(np.mean(successes)),
        return_mean=float(np.mean(returns)),
        episode_length_mean=float(np.mean(lengths)),
    )
