"""The sampling and weight-sync steps that Diffusion Policy's and TD-MPC2's training steps share.

Both algorithms write their own ``training_step`` (RLlib has no base class for "sample env steps,
then learn from a store of our own"), and both begin and end it the same way: sample about ``n``
env steps from every EnvRunner (RLlib's ``synchronous_parallel_sample``, timed and aggregated as
RLlib's own algorithms do), and push the learner's inference weights to the EnvRunners.
"""

from __future__ import annotations

from typing import Any

from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.execution.rollout_ops import synchronous_parallel_sample
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    ENV_RUNNER_SAMPLING_TIMER,
    SYNCH_WORKER_WEIGHTS_TIMER,
    TIMERS,
)


def sample_env_steps(algo: Any, max_env_steps: int) -> list[SingleAgentEpisode]:
    """About ``max_env_steps`` env steps over all EnvRunners, as episode fragments; their
    metrics aggregated under ``env_runners``."""
    with algo.metrics.log_time((TIMERS, ENV_RUNNER_SAMPLING_TIMER)):
        episodes, env_runner_results = synchronous_parallel_sample(
            worker_set=algo.env_runner_group,
            max_env_steps=max_env_steps,
            concat=True,
            sample_timeout_s=algo.config.sample_timeout_s,
            _uses_new_env_runners=True,
            _return_metrics=True,
        )
    algo.metrics.aggregate(env_runner_results, key=ENV_RUNNER_RESULTS)
    return list(episodes)


def sync_inference_weights(algo: Any) -> None:
    """The learner's weights (module buffers included) to every EnvRunner, timed."""
    with algo.metrics.log_time((TIMERS, SYNCH_WORKER_WEIGHTS_TIMER)):
        algo.env_runner_group.sync_weights(
            from_worker_or_learner_group=algo.learner_group,
            policies=[DEFAULT_MODULE_ID],
            global_vars=None,
            inference_only=True,
        )
