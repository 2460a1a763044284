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

#: Off-policy learner metrics (SAC §VI.E, RLPD §VI.B), logged per module under ``learners/``.
#: ρ · E_π[P_total] added to the SAC policy objective (the expected unused-action term under π).
SAC_POLICY_PENALTY = "bidir/policy_penalty"
#: Mean stored per-step penalty p_t (before ρ) of the replayed transitions: proves that the
#: EnvRunner-side penalty survives the replay buffer.
SAC_BATCH_STEP_PENALTY = "bidir/batch_step_penalty"
#: Share of replayed transitions that come from reverse episodes.
SAC_BATCH_REVERSE_FRACTION = "bidir/batch_reverse_fraction"
#: Mean Q(s, a) of the replayed forward / reverse transitions (one critic, split by direction).
SAC_QF_MEAN_FORWARD = "bidir/qf_mean_forward"
SAC_QF_MEAN_REVERSE = "bidir/qf_mean_reverse"
#: Share of demonstration transitions in the batches the RLPD learner trained on.
RLPD_BATCH_DEMO_FRACTION = "rlpd/batch_demo_fraction"
#: Critic and actor updates the RLPD learner performed (UTD: critic ≫ actor).
RLPD_CRITIC_UPDATES = "rlpd/critic_updates"
RLPD_ACTOR_UPDATES = "rlpd/actor_updates"

#: Evaluation protocol results (DESIGN.md "Experiment protocol").
EVAL_SUCCESS_RATE = "evaluation/success_rate"
EVAL_RETURN_MEAN = "evaluation/return_mean"
EVAL_EPISODE_LENGTH_MEAN = "evaluation/episode_length_mean"
EVAL_EPISODES = "evaluation/episodes"

#: RLlib's own result keys we read.
RLLIB_ENV_STEPS_LIFETIME = "num_env_steps_sampled_lifetime"
RLLIB_EPISODE_RETURN_MEAN = "episode_return_mean"


LEARNERS = "learners"
#: RLlib's module id of a single-agent run.
DEFAULT_MODULE = "default_policy"


def result_key(name: str) -> str:
    """Full key of an EnvRunner-side (callback) metric inside a flattened training result."""
    return f"{ENV_RUNNERS}/{name}"


def learner_key(name: str, module: str | None = None) -> str:
    """Full key of a learner-side metric: logged by a connector (no module) or per module."""
    return f"{LEARNERS}/{name}" if module is None else f"{LEARNERS}/{module}/{name}"


#: Learner-side metrics of the PPO family (logged per module under ``learners/<module>/``).
KL_TARGET = "kl_target"
LAGRANGE_MULTIPLIER = "lagrange_multiplier"
COST_VF_LOSS = "cost_vf_loss"
EPISODE_COST_MEAN = "episode_cost_mean"
