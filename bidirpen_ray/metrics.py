"""Metric-key constants shared by callbacks, learners, Tune, MLflow export and reports.

One module, so a renamed metric cannot silently split a learning curve in two.
Keys logged by RLlib callbacks end up under ``env_runners/`` in a training result;
``result_key`` gives that full path.
"""

from __future__ import annotations

ENV_RUNNERS = "env_runners"

#: Fraction of training episodes that ended in success (last-step ``success`` flag).
SUCCESS_RATE = "success_rate"
#: Success rate of forward / reverse training episodes separately (§III.C).
SUCCESS_RATE_FORWARD = "success_rate_forward"
SUCCESS_RATE_REVERSE = "success_rate_reverse"
#: Share of training episodes that started in reverse (empirical 1 − λ).
REVERSE_EPISODE_FRACTION = "reverse_episode_fraction"
#: Episode return of the environment's own reward (before penalties) and after r' = r − ρ p.
RAW_RETURN_MEAN = "raw_return_mean"
ADJUSTED_RETURN_MEAN = "adjusted_return_mean"
#: Penalty components per episode (§III.B–C, §IV), before ρ.
PENALTY_DEV_FORWARD = "penalty/dev_forward"
PENALTY_DEV_REVERSE = "penalty/dev_reverse"
PENALTY_UNUSED = "penalty/unused"
PENALTY_TOTAL = "penalty/total"

#: Evaluation protocol results (DESIGN.md "Experiment protocol").
EVAL_SUCCESS_RATE = "evaluation/success_rate"
EVAL_RETURN_MEAN = "evaluation/return_mean"
EVAL_EPISODE_LENGTH_MEAN = "evaluation/episode_length_mean"
EVAL_EPISODES = "evaluation/episodes"

#: RLlib's own result keys we read.
RLLIB_ENV_STEPS_LIFETIME = "num_env_steps_sampled_lifetime"
RLLIB_EPISODE_RETURN_MEAN = "episode_return_mean"
RLLIB_EPISODE_LEN_MEAN = "episode_len_mean"


def result_key(name: str) -> str:
    """Full key of a callback metric inside an RLlib training result."""
    return f"{ENV_RUNNERS}/{name}"
