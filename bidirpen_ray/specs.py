"""Frozen, typed settings that cross the Ray boundary (EnvRunners, learners, connectors).

Built once from the validated schema (:mod:`bidirpen_ray.config.schema`, which holds every default
and every range check) and passed as objects to the env wrappers, the learner connectors and the
learners. No field has a default here on purpose: a default in two places is how they drift apart.
Frozen dataclasses pickle by value, so remote actors get exactly the driver's settings.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

Norm = Literal["squared", "l2"]
DeviationReduce = Literal["sum", "mean"]
UnusedMode = Literal["off_reference", "coverage", "none"]


@dataclass(frozen=True)
class PenaltySpec:
    """The bidirectional penalty of one experiment (§III.B–C, §IV, §VI.D).

    ``p_t = ω_D · (ω_dev · d_t + ω_unused · u_t)``, ``r'_t = r_t − ρ · p_t`` (README "Method");
    :mod:`bidirpen_ray.penalty_inputs` computes it from the env's infos. Built by
    ``PenaltyConfig.spec`` (one field per schema field, ``enabled`` aside: a run without the
    penalty carries ``None`` instead of a spec). β, the KL weight of the same objective, is not
    here: the KL term acts with the penalty off too, so it is :attr:`LearnerSpec.beta`.
    """

    rho: float
    omega_f: float
    omega_r: float
    omega_dev: float
    omega_unused: float
    c_unused: float
    norm: Norm
    threshold: float | None
    reduce: DeviationReduce
    unused_mode: UnusedMode
    action_tolerance: float


@dataclass(frozen=True)
class ReverseCurriculumSpec:
    """RFCL's reverse curriculum over demo states (Tao et al. 2024; §III.C)."""

    step_size: int
    success_streak: int
    start_weights: tuple[float, ...]
    solved_fraction: float
    base_time_limit: int
    time_limit_divisor: int


@dataclass(frozen=True)
class ForwardCurriculumSpec:
    """Prioritized level replay over forward reset seeds (Jiang et al. 2021; §III.C)."""

    num_seeds: int
    first_seed: int
    temperature: float
    staleness_coef: float
    score_window: int


@dataclass(frozen=True)
class CurriculumSpec:
    """What the curriculum reset wrapper needs (§III.C, Fig. 6): demos, λ and both curricula."""

    demos: str
    bidirectional: bool
    forward_fraction: float
    #: ``mixed`` (λ every reset) or ``staged`` (RFCL: reverse only, then forward only).
    schedule: str
    reverse: ReverseCurriculumSpec
    forward: ForwardCurriculumSpec
    seed: int


@dataclass(frozen=True)
class DemoSpec:
    """The experiment's one demonstration dataset (README "Method", §III.C, §VI.A–B).

    One ``.h5`` + ``.json`` pair in ManiSkill's trajectory format serves every consumer: the
    reverse curriculum's start states, the penalty's reference trajectories τ*, ``ppo_kl``'s
    behaviour-cloned π_target and RLPD's offline buffer. On the grid maze the demos are the BFS
    paths, written in the same format.

    Attributes:
        path: The ``.h5`` file (its ``.json`` lies beside it).
        env_id: Task the demos must belong to (``env_info.env_id`` of the file).
        generate: True when ``path`` is the cache default, made on first use on the driver;
            False for a user's ``env.demos`` file, used as is.
        generate_count: How many demos to generate when ``generate`` and the file is missing
            (``env.num_demos``); a consumer uses the first ``num_demos`` of its own.
        env_kwargs: Constructor kwargs of the task the demos are generated with (the grid's
            start and observation options, ManiSkill's ``control_mode``).
    """

    path: str
    env_id: str
    generate: bool
    generate_count: int
    env_kwargs: Mapping[str, Any]


@dataclass(frozen=True)
class KLTargetSpec:
    """π_target of the β·KL(π_θ ‖ π_target) term, fit by behaviour cloning (§III.B, §VI.A).

    Attributes:
        demos: The dataset (its observations and actions are the BC pairs).
        num_demos: The first ``num_demos`` demos of it are used.
        hidden_sizes: π_target's MLP widths (the policy's own).
        bc_epochs: Full-batch Adam steps.
        bc_lr: Their learning rate.
    """

    demos: DemoSpec
    num_demos: int
    hidden_sizes: tuple[int, ...]
    bc_epochs: int
    bc_lr: float


@dataclass(frozen=True)
class LagrangianSpec:
    """PPO-Lagrangian's multiplier λ_L (§VI.A baseline): max J_r subject to J_c ≤ d.

    Attributes:
        cost_limit: d, the allowed mean episode penalty cost.
        multiplier_lr: η of λ_L ← clip(λ_L + η (Ĵ_c − d), 0, λ_max).
        multiplier_max: λ_max.
    """

    cost_limit: float
    multiplier_lr: float
    multiplier_max: float


@dataclass(frozen=True)
class LearnerSpec:
    """Everything our learners read of the experiment (``learner_config_dict``; §III.B–C, §VI).

    Built by :func:`bidirpen_ray.config.learner.learner_spec_for`, read back by
    :func:`bidirpen_ray.config.learner.learner_spec`.

    Attributes:
        penalty: The penalty, or ``None`` with the penalty off (Table I's switch).
        bidirectional: Reverse starts on (Table I's switch): PPO gets the V_F/V_R heads.
        beta: β of β·KL(π_θ ‖ π_target) (§III.B), resolved (``ppo_kl``'s default applied);
            0 disables the term.
        kl_target: π_target's behaviour-cloning settings, ``None`` without the KL term.
        lagrangian: PPO-Lagrangian's multiplier settings (read by that learner only).
    """

    penalty: PenaltySpec | None
    bidirectional: bool
    beta: float
    kl_target: KLTargetSpec | None
    lagrangian: LagrangianSpec
