"""Metric-key constants shared by callbacks, learners, Tune, MLflow export, reports and the CLI.

One module, so a renamed metric cannot silently split a learning curve in two: every result key
this package writes or reads (RLlib's, Tune's, the trial's own) is named here and nowhere else.
Keys logged by RLlib callbacks end up under ``env_runners/`` in a training result;
``result_key`` gives that full path.
"""

from __future__ import annotations

#: Top-level sections of an RLlib training result (EnvRunner side, learner side).
ENV_RUNNERS = "env_runners"
LEARNERS = "learners"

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
#: β-weighted §VI.B distillation loss on the batch's demo rows (``rlpd.distill_weight`` > 0).
RLPD_DISTILL_LOSS = "rlpd/distill_loss"
RLPD_ACTOR_UPDATES = "rlpd/actor_updates"

#: Evaluation protocol results (§V; docs/method.md "Evaluation protocol").
EVAL_SUCCESS_RATE = "evaluation/success_rate"
EVAL_RETURN_MEAN = "evaluation/return_mean"
EVAL_EPISODE_LENGTH_MEAN = "evaluation/episode_length_mean"
EVAL_EPISODES = "evaluation/episodes"
#: Evaluations during training (``evaluation.interval_env_steps``): success rate, mean return,
#: episodes, and the run's wall seconds when it was taken (training time, evaluations excluded).
PERIODIC_EVAL_SUCCESS_RATE = "periodic_evaluation/success_rate"
PERIODIC_EVAL_RETURN_MEAN = "periodic_evaluation/return_mean"
PERIODIC_EVAL_EPISODES = "periodic_evaluation/episodes"
PERIODIC_EVAL_TRAIN_SECONDS = "periodic_evaluation/train_seconds"

#: RLlib's own result keys we read.
RLLIB_ENV_STEPS_LIFETIME = "num_env_steps_sampled_lifetime"
RLLIB_EPISODE_RETURN_MEAN = "episode_return_mean"

#: Progress of the curricula (§III.C), logged by ``curriculum/callback.py`` under
#: ``env_runners/curriculum/``; :func:`curriculum_key` gives the full path.
CURRICULUM_PREFIX = "curriculum/"
#: Finished episodes the driver's curricula have recorded so far.
CURRICULUM_EPISODES_RECORDED = "episodes_recorded"
#: RFCL stage of ``curriculum.schedule: staged`` (1: reverse starts, 2: forward starts).
CURRICULUM_STAGE = "stage"
#: RFCL's reverse curriculum (``ReverseCurriculum.progress``): mean t_i / T_i over the demos, the
#: share of demos solved, whether the stage is done, and the start pointers t_i themselves.
REVERSE_MEAN_RELATIVE_POINTER = "reverse/mean_relative_pointer"
REVERSE_SOLVED_FRACTION = "reverse/solved_fraction"
REVERSE_STAGE_DONE = "reverse/stage_done"
REVERSE_START_POINTERS = "reverse/start_pointers"
#: The pointers t_i as min / mean / max (the callback logs these instead of the list), and how
#: many moved back in the last iteration.
REVERSE_MIN_START_POINTER = "reverse/min_start_pointer"
REVERSE_MEAN_START_POINTER = "reverse/mean_start_pointer"
REVERSE_MAX_START_POINTER = "reverse/max_start_pointer"
REVERSE_POINTER_MOVES = "reverse/pointer_moves"
#: Prioritized level replay over forward seeds (``ForwardCurriculum.progress``).
FORWARD_SEEN_FRACTION = "forward/seen_fraction"
FORWARD_MEAN_SCORE = "forward/mean_score"
FORWARD_RECENT_SUCCESS_RATE = "forward/recent_success_rate"
FORWARD_RECENT_RETURN_MEAN = "forward/recent_return_mean"
FORWARD_MAX_PROBABILITY = "forward/max_probability"

#: The result a Tune trial reports every iteration (``tune/trainable.py``), on top of the
#: flattened ``env_runners/`` and ``learners/`` metrics.
#: What ASHA and Optuna compare: the training success rate while training (0 before the first
#: finished episode), the evaluation success rate on the trial's last result.
SCORE = "score"
#: The episode penalty P_total (learner side for PPO, env side for SAC / RLPD; 0 with the penalty
#: off), the second objective of a multi-objective search.
PENALTY_COST = "penalty_cost"
#: Env steps sampled so far.
ENV_STEPS = "env_steps"
#: The learning curve's x axis: env steps, or iterations for a run that samples no env steps
#: (plain Diffusion Policy; ``training.progress_step``).
PROGRESS_STEP = "progress_step"
#: What ``progress_step`` counts: ``"steps"`` or ``"iterations"``.
PROGRESS_UNIT = "progress_unit"
#: True on the trial's last result only (after the protocol's evaluation).
TRIAL_DONE = "trial_done"
#: True on a result that repeats a finished trial's final result (the driver died after it).
REPLAYED_FINAL_RESULT = "replayed_final_result"
#: The trial's own iteration count, continued across restores.
TRIAL_ITERATION = "trial_iteration"
#: True on the result that carries a checkpoint asked for by a SIGUSR1 (``tune/preemption.py``).
PREEMPTION_CHECKPOINT = "preemption_checkpoint"
#: Where the trial runs: its Ray node and host, and the Ray nodes of its remote EnvRunners and
#: remote learners (comma-separated node ids, one per actor; empty when they run in the trial's
#: own process).
NODE_ID = "ray_node_id"
HOSTNAME = "hostname"
ENV_RUNNER_NODES = "env_runner_node_ids"
LEARNER_NODES = "learner_node_ids"
#: The placement keys, tagged on the trial's MLflow run (``tracking/tune_runs.py``).
PLACEMENT_KEYS = (NODE_ID, HOSTNAME, ENV_RUNNER_NODES, LEARNER_NODES)

#: Tune's own result keys we read.
TUNE_TRAINING_ITERATION = "training_iteration"
TUNE_TRIAL_ID = "trial_id"
TUNE_TIMESTAMP = "timestamp"

#: RLlib's module id of a single-agent run.
DEFAULT_MODULE = "default_policy"


def result_key(name: str) -> str:
    """Full key of an EnvRunner-side (callback) metric inside a flattened training result."""
    return f"{ENV_RUNNERS}/{name}"


def learner_key(name: str, module: str | None = None) -> str:
    """Full key of a learner-side metric: logged by a connector (no module) or per module."""
    return f"{LEARNERS}/{name}" if module is None else f"{LEARNERS}/{module}/{name}"


def curriculum_key(name: str) -> str:
    """Full key of a curriculum progress metric (e.g. :data:`REVERSE_SOLVED_FRACTION`)."""
    return result_key(f"{CURRICULUM_PREFIX}{name}")


#: Learner-side metrics of the PPO family (logged per module under ``learners/<module>/``).
KL_TARGET = "kl_target"
LAGRANGE_MULTIPLIER = "lagrange_multiplier"
COST_VF_LOSS = "cost_vf_loss"
EPISODE_COST_MEAN = "episode_cost_mean"
