"""The protocol's evaluation of a policy (§V; docs/method.md, "Evaluation protocol").

:func:`evaluate_module` runs the evaluation episodes with an RL module in this process: forward
starts from the task's ordinary initial distribution (no reverse starts, no penalty shaping),
reset seeds ``evaluation.seed + i``, the module's deterministic mode unless
``evaluation.deterministic`` is off, success read at the episode's end. The run loop
(:mod:`bidirpen_ray.training`) calls it at the end of a run and for the periodic evaluations
of the learning curve.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.distribution.torch.torch_distribution import TorchSquashedGaussian
from ray.rllib.core.rl_module.rl_module import RLModule

from bidirpen_ray import info_keys, metrics
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.runtime.bridge import env_config_for
from bidirpen_ray.runtime.env_factory import make_single_training_env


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


def evaluate_module(
    module: RLModule, exp: ExperimentConfig, episodes: int | None = None
) -> EvaluationResult:
    """Run the protocol's evaluation episodes with ``module`` in this process (§V).

    Forward starts from the ordinary initial distribution (no reverse starts, no penalty shaping),
    reset seeds ``exp.evaluation.seed + i``, actions from the module's inference distribution
    (its deterministic mode unless ``exp.evaluation.deterministic`` is off), or the actions it
    emits itself (Diffusion Policy: chunked execution, its state reset at every episode start).
    Success is read from
    the last step's ``info_keys.SUCCESS`` info (success-at-end).

    The module's own randomness (MPPI's samples and elite draw, a stochastic policy's actions)
    comes from torch's RNG seeded with ``exp.evaluation.seed`` inside a fork of it: evaluating
    one policy twice gives one result, and the training's RNG stream is left as it was (before,
    a planner's evaluation drew from it, so how often a run evaluated changed how it trained).
    """
    with torch.random.fork_rng(devices=_cuda_devices(module)):
        torch.manual_seed(exp.evaluation.seed)
        return _evaluate_module(module, exp, episodes)


def _cuda_devices(module: RLModule) -> list[int]:
    """The CUDA devices ``module``'s parameters are on (whose RNG the evaluation forks too)."""
    if not isinstance(module, torch.nn.Module):
        return []
    return sorted({p.device.index or 0 for p in module.parameters() if p.device.type == "cuda"})


def _evaluate_module(
    module: RLModule, exp: ExperimentConfig, episodes: int | None
) -> EvaluationResult:
    n_episodes = episodes or exp.evaluation.episodes
    env_config = env_config_for(exp, evaluation=True)
    env = make_single_training_env(env_config)
    rng_seed = exp.evaluation.seed
    # Stateful modules (Diffusion Policy) emit actions themselves and have no distribution.
    dist_cls = None if module.is_stateful() else module.get_inference_action_dist_cls()
    successes, returns, lengths = [], [], []
    try:
        for episode in range(n_episodes):
            obs, info = env.reset(seed=rng_seed + episode)
            done, total, steps = False, 0.0, 0
            state = initial_batched_state(module)
            while not done:
                action, state = module_action(
                    module, obs, state, dist_cls, exp.evaluation.deterministic
                )
                obs, reward, terminated, truncated, info = env.step(action)
                total += float(reward)
                steps += 1
                done = terminated or truncated
            successes.append(float(bool(info.get(info_keys.SUCCESS, False))))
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


def initial_batched_state(module: RLModule) -> dict[str, torch.Tensor] | None:
    """A stateful module's initial state for one env (batch of 1), None for the others."""
    if not module.is_stateful():
        return None
    return {k: torch.as_tensor(v)[None] for k, v in module.get_initial_state().items()}


def module_action(
    module: RLModule,
    obs: Any,
    state: dict[str, torch.Tensor] | None,
    dist_cls: Any,
    deterministic: bool,
) -> tuple[np.ndarray, dict[str, torch.Tensor] | None]:
    """One env action of ``module`` for ``obs`` and its next state (stateful modules only).

    A module that emits actions itself (Diffusion Policy's chunks) is taken at its word; the
    others give the inputs of their inference distribution ``dist_cls``, whose mode or a sample
    is taken (:func:`policy_action`).
    """
    batch: dict[str, Any] = {Columns.OBS: torch.as_tensor(obs[None])}
    if state is not None:
        batch[Columns.STATE_IN] = state
    with torch.no_grad():
        out = module.forward_inference(batch)
    next_state = out.get(Columns.STATE_OUT) if state is not None else None
    if Columns.ACTIONS in out:
        return np.asarray(torch.as_tensor(out[Columns.ACTIONS])[0].cpu()), next_state
    if dist_cls is None:
        raise ValueError("a module without an inference distribution must emit actions")
    dist = dist_cls.from_logits(out[Columns.ACTION_DIST_INPUTS])
    return np.asarray(policy_action(dist, deterministic)[0].detach().cpu()), next_state


def policy_action(dist: Any, deterministic: bool) -> torch.Tensor:
    """An action of the module's inference distribution: a sample, or its deterministic mode.

    RLlib's ``TorchSquashedGaussian.to_deterministic()`` returns the Gaussian's mean *before*
    the tanh squash (2.60), which is not the policy's mode in action space; for it the mode is
    squashed here the way its samples are (``low + (tanh(μ) + 1) / 2 · (high − low)``).
    """
    if not deterministic:
        return torch.as_tensor(dist.sample())
    if isinstance(dist, TorchSquashedGaussian):
        low, high = dist.low, dist.high
        return torch.clamp(((torch.tanh(dist.loc) + 1.0) / 2.0) * (high - low) + low, low, high)
    return torch.as_tensor(dist.to_deterministic().sample())
