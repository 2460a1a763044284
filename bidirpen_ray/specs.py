"""Frozen, typed settings that cross the Ray boundary (EnvRunners, learners, connectors).

Two kinds, each field declared exactly once:

- the settings models of the sections that the lowest layers consume whole -- the penalty
  (:class:`PenaltySpec`) and the curricula (:class:`CurriculumSettings` with
  :class:`ReverseCurriculumSpec` and :class:`ForwardCurriculumSpec`). Their defaults and ranges
  live here, and :mod:`bidirpen_ray.config.schema` composes them into the experiment schema, so
  the env wrappers and curricula receive the validated section itself, never a field-by-field
  copy;
- frozen dataclasses without defaults for what is derived from the experiment (the demo file,
  π_target, the learners' view), built once in :mod:`bidirpen_ray.config`.

Frozen models and dataclasses pickle by value, so remote actors get exactly the driver's settings.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, field_validator

Norm = Literal["squared", "l2"]
DeviationReduce = Literal["sum", "mean"]
UnusedMode = Literal["off_reference", "coverage", "none"]

NonNegative = Annotated[float, Field(ge=0.0)]
UnitInterval = Annotated[float, Field(ge=0.0, le=1.0)]
PositiveInt = Annotated[int, Field(gt=0)]

#: How far the reverse curriculum's start weights may sum away from 1.
START_WEIGHT_TOLERANCE = 1e-6


class _Settings(BaseModel):
    """Base of the settings models declared here: frozen, no unknown keys, finite numbers."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class PenaltySpec(_Settings):
    """The bidirectional penalty's weights and terms (§III.B–C, §IV, §VI.D; docs/method.md).

    ``p_t = ω_D · (ω_dev · d_t + ω_unused · u_t)``, ``r'_t = r_t − ρ · p_t``;
    :mod:`bidirpen_ray.penalty_inputs` computes it from the env's infos. The experiment's
    ``penalty`` section (``PenaltyConfig`` in :mod:`bidirpen_ray.config.schema`) is this model
    plus the Table I switch ``enabled`` and β; a run without the penalty carries ``None``
    instead of a spec. β, the KL weight of the same objective, is not here: the KL term acts
    with the penalty off too, so it is :attr:`LearnerSpec.beta`.
    """

    rho: NonNegative = Field(0.01, description="ρ: weight of P_total in the adjusted reward.")
    omega_f: NonNegative = Field(0.5, description="ω_F: weight of forward-episode penalties.")
    omega_r: NonNegative = Field(0.5, description="ω_R: weight of reverse-episode penalties.")
    omega_dev: NonNegative = Field(0.7, description="ω_dev: weight of the deviation term (§V).")
    omega_unused: NonNegative = Field(0.3, description="ω_unused: weight of the unused term (§V).")
    c_unused: NonNegative = Field(1.0, description="C_unused: cost of one unused action.")
    norm: Norm = Field("l2", description="§III.B squared / §VI.D L2.")
    threshold: NonNegative | None = Field(None, description="h: deviations below h cost nothing.")
    reduce: DeviationReduce = Field("sum", description="Episode value of deviations.")
    unused_mode: UnusedMode = Field(
        "off_reference",
        description="off_reference: per step a_t ∉ A*_t (§VI.D); "
        "coverage: never-taken actions (§III.D).",
    )
    action_tolerance: NonNegative = Field(
        0.1,
        description="Continuous actions: a_t counts as off-reference when ||a_t − a*_t||_∞ "
        "exceeds this (§VI.D).",
    )

    @classmethod
    def of(cls, settings: PenaltySpec) -> PenaltySpec:
        """The plain spec of ``settings`` (a subclass instance such as the schema's section)."""
        return cls.model_validate(settings.model_dump(include=set(cls.model_fields)))


class ReverseCurriculumSpec(_Settings):
    """RFCL's reverse curriculum over demo states (Tao et al. 2024; §III.C), both task families."""

    step_size: PositiveInt = Field(1, description="δ: how far t_i moves back after a streak.")
    success_streak: PositiveInt = Field(
        3, description="m: consecutive successes started at t_i that move it."
    )
    start_weights: tuple[NonNegative, ...] = Field(
        (0.5, 0.25, 0.125, 0.0625, 0.0625),
        description="Probabilities of starting at t_i + k, k = 0, 1, ...",
    )
    solved_fraction: Annotated[float, Field(gt=0.0, le=1.0)] = Field(
        0.9, description="The reverse stage ends when more than this share of demos is solved."
    )
    base_time_limit: PositiveInt = Field(16, description="Reverse time limit: base + ...")
    time_limit_divisor: PositiveInt = Field(3, description="... + (T_i − start) // divisor.")

    @field_validator("start_weights")
    @classmethod
    def _weights_sum_to_one(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if not value or abs(sum(value) - 1.0) > START_WEIGHT_TOLERANCE:
            raise ValueError(f"start_weights must be non-empty and sum to 1, got {list(value)}")
        return value


class ForwardCurriculumSpec(_Settings):
    """Prioritized level replay over reset seeds (Jiang et al. 2021; §III.C), both families."""

    num_seeds: PositiveInt = Field(1000, description="Size of the replayed reset-seed pool.")
    first_seed: Annotated[int, Field(ge=0)] = Field(0, description="Seeds first_seed, +1, ...")
    temperature: Annotated[float, Field(gt=0.0)] = Field(
        0.1, description="PLR's rank-transform temperature: P_S(i) ∝ rank(S_i)^(-1/temperature)."
    )
    staleness_coef: UnitInterval = Field(
        0.1, description="PLR's weight of the staleness distribution P_C in the replay mix."
    )
    score_window: PositiveInt = Field(5, description="Recent episodes per seed in its score.")


class CurriculumSettings(_Settings):
    """Bidirectional learning: start mixture λ and value-head mixture α (§III.C, Fig. 6).

    The experiment's ``curriculum`` section. On both task families (grid maze and ManiSkill) a
    reverse episode resets to a demo state chosen by the ``reverse`` curriculum (RFCL), and
    forward starts are replayed by the ``forward`` curriculum (PLR); the curriculum reset
    wrapper is the one place λ is applied.
    """

    bidirectional: bool = Field(False, description="Bidirectional switch of Table I.")
    forward_fraction: UnitInterval = Field(
        0.5,
        description="λ of q_c = λ q_F + (1 − λ) q_R: share of episodes started forward "
        "(the rest start in reverse). Only used when bidirectional is on.",
    )
    alpha: UnitInterval = Field(0.5, description="α of V_C = α V_F + (1 − α) V_R.")
    schedule: Literal["mixed", "staged"] = Field(
        "mixed",
        description="mixed: every reset starts forward with probability λ (§III.C). staged: "
        "RFCL's two stages -- reverse starts only until the reverse stage is done "
        "(curriculum.reverse.solved_fraction of the demos solved from their first state), then "
        "forward (PLR) starts only; RLPD then also keeps the stage-1 replay as offline data.",
    )
    reverse: ReverseCurriculumSpec = Field(default_factory=ReverseCurriculumSpec)
    forward: ForwardCurriculumSpec = Field(default_factory=ForwardCurriculumSpec)


class KLTargetSettings(_Settings):
    """How π_target of the β·KL term is fit to the run's demos by behaviour cloning (§III.B,
    §VI.A): the experiment's ``algorithm.kl_target`` section."""

    bc_epochs: PositiveInt = Field(200, description="Full-batch Adam steps of the BC fit.")
    bc_lr: Annotated[float, Field(gt=0.0)] = Field(1e-3, description="Their learning rate.")


class CurriculumSpec(CurriculumSettings):
    """What the curriculum reset wrapper needs (§III.C, Fig. 6): the experiment's curriculum
    section whole, plus its demo file, the run's demo count and seed (:func:`curriculum_spec`).

    The reverse starts (and ManiSkill's references τ*) are the first ``num_demos`` demos of the
    file (all of it for ``None``), the same demos every other consumer of the run reads.
    """

    demos: str
    num_demos: PositiveInt | None
    seed: int


def curriculum_spec(settings: CurriculumSettings, *, demos: DemoSpec, seed: int) -> CurriculumSpec:
    """The wrapper's :class:`CurriculumSpec`: ``settings`` (every field, as validated) with the
    run's demo file and count and the run's seed."""
    return CurriculumSpec(**dict(settings), demos=demos.path, num_demos=demos.num_demos, seed=seed)


@dataclass(frozen=True)
class DemoSpec:
    """The experiment's one demonstration dataset (§III.C, §VI.A–B; docs/method.md
    "Reference trajectories").

    One ``.h5`` + ``.json`` pair in ManiSkill's trajectory format serves every consumer: the
    reverse curriculum's start states, the penalty's reference trajectories τ*, ``ppo_kl``'s
    behaviour-cloned π_target and RLPD's offline buffer. On the grid maze the demos are the BFS
    paths, written in the same format.

    Attributes:
        path: The ``.h5`` file (its ``.json`` lies beside it).
        env_id: Task the demos must belong to (``env_info.env_id`` of the file).
        generate: True when ``path`` is the cache default, made on first use on the driver;
            False for a user's ``env.demos`` file, used as is.
        num_demos: The run's one demo count (``env.num_demos``): every consumer reads the first
            ``num_demos`` demos of the file; with ``generate``, a cache holding fewer is
            extended to this many. ``None`` (a user's file only): all of its demos.
        env_kwargs: Constructor kwargs of the task the demos are generated with (the grid's
            start and observation options, ManiSkill's ``control_mode``).
    """

    path: str
    env_id: str
    generate: bool
    num_demos: int | None
    env_kwargs: Mapping[str, Any]


@dataclass(frozen=True)
class KLTargetSpec:
    """π_target of the β·KL(π_θ ‖ π_target) term, fit by behaviour cloning (§III.B, §VI.A).

    Attributes:
        demos: The run's demos (their (o_t, a_t) are the BC pairs).
        hidden_sizes: π_target's MLP widths (the policy's own).
        settings: The experiment's ``algorithm.kl_target`` section, whole.
    """

    demos: DemoSpec
    hidden_sizes: tuple[int, ...]
    settings: KLTargetSettings


@dataclass(frozen=True)
class LearnerSpec:
    """Everything our learners read of the experiment (``learner_config_dict``; §III.B–C, §VI).

    Built by :func:`bidirpen_ray.config.specs.learner_spec_for`, read back by
    :func:`bidirpen_ray.config.specs.learner_spec`.

    Attributes:
        penalty: The penalty, or ``None`` with the penalty off (Table I's switch).
        bidirectional: Reverse starts on (Table I's switch): PPO gets the V_F/V_R heads.
        beta: β of β·KL(π_θ ‖ π_target) (§III.B), resolved (``ppo_kl``'s default applied);
            0 disables the term.
        kl_target: π_target's behaviour-cloning settings, ``None`` without the KL term.
    """

    penalty: PenaltySpec | None
    bidirectional: bool
    beta: float
    kl_target: KLTargetSpec | None


SettingsT = TypeVar("SettingsT")


class SettingsError(ValueError, TypeError):
    """A settings object missing from its mapping or of the wrong type (:func:`settings_of`).

    Both a ``ValueError`` and a ``TypeError``: the per-module checks it replaced raised one or the
    other, and whoever caught either (the CLI's ``except ValueError``) still does.
    """


def settings_of(
    mapping: Mapping[str, Any],
    key: str,
    kind: type[SettingsT],
    *,
    owner: str,
    hint: str,
    mapping_name: str = "model_config",
) -> SettingsT:
    """``mapping[key]`` when it is a ``kind``: how the RL modules and learners read back the frozen
    settings their RLlib configs carry (``model_config``, ``learner_config_dict``).

    It lives here, in the lowest layer, because :func:`bidirpen_ray.config.specs.learner_spec`
    reads its :class:`LearnerSpec` with it, and ``config/`` may import nothing above itself
    (``algorithms/`` is above it; docs/architecture.md "Layers").

    Args:
        mapping: The config that should carry the settings.
        key: Their key in ``mapping``.
        kind: Their type (``object`` for any value, where only presence is checked).
        owner: Who reads them, for the message ("the Diffusion Policy module").
        hint: How to build the config that carries them, ending the message.
        mapping_name: What ``mapping`` is called in the message.

    Raises:
        SettingsError: ``key`` is missing or holds no ``kind``; the message names ``owner``, the
            key, the expected type, what was found (the keys present, where it is missing) and
            ``hint``.
    """
    if key not in mapping:
        found = f"nothing (no such key; keys: {sorted(map(str, mapping))})"
    else:
        value = mapping[key]
        if isinstance(value, kind):
            return value
        found = type(value).__name__
    raise SettingsError(
        f"{owner}: {mapping_name}[{key!r}] must be a {kind.__name__}, got {found}; {hint}"
    )
