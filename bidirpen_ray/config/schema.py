"""Typed experiment schema: one model per concern.

Sections: env, algorithm, penalty, curriculum, stop, evaluation, tune, tracking.

The defaults are the *embedded default experiment* (``bidirpen train`` without ``--config``): PPO
on the 8x8 grid maze, sized to learn in about a minute on 2 cores. The paper's own defaults (§V:
lr 3e-4, ω_dev 0.7, ω_unused 0.3) live in ``tune_configs/base.yaml``.

Every model forbids unknown keys, so a typo in a YAML file is an error instead of a silently ignored
setting. Ranges follow the paper: weights (ω, C_unused, ρ, β) are non-negative (§III.B–C), the
mixing coefficients α (value heads, §III.C Fig. 6) and λ (start distribution) lie in [0, 1].
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from bidirpen_ray.envs.registry import available_envs

NonNegative = Annotated[float, Field(ge=0.0)]
UnitInterval = Annotated[float, Field(ge=0.0, le=1.0)]
PositiveInt = Annotated[int, Field(gt=0)]

#: Algorithms the `train` command can build (builders: ``config/bridge.py``).
ALGORITHM_NAMES: tuple[str, ...] = ("ppo", "sac", "rlpd", "ppo_lagrangian", "ppo_kl")
#: Algorithms whose penalty is computed on the EnvRunner side and stored with each transition
#: (DESIGN.md "RLlib": replayed n-step samples must carry it); the others compute it on the
#: learner from whole episodes.
OFF_POLICY_ALGORITHMS: frozenset[str] = frozenset({"sac", "rlpd"})

#: β of the PPO + KL baseline when the config leaves penalty.beta unset.
DEFAULT_PPO_KL_BETA = 0.1

#: The four configurations of the paper's Table I: name -> (penalty on, bidirectional on).
VARIANTS: dict[str, tuple[bool, bool]] = {
    "baseline": (False, False),
    "penalty": (True, False),
    "bidirectional": (False, True),
    "penalty_bidirectional": (True, True),
}


class _Section(BaseModel):
    """Base for every config section: unknown keys and silent type coercion are errors."""

    model_config = ConfigDict(extra="forbid", strict=False, validate_assignment=True)


class EnvConfig(_Section):
    """The task and how its episodes start (§III.A grid maze; ManiSkill tasks arrive later)."""

    name: str = Field("GridMaze-8x8-v0", description="Registered env name (`bidirpen envs`).")
    max_episode_steps: PositiveInt | None = Field(
        None, description="Episode time limit; None keeps the env's own default."
    )
    random_start: bool = Field(
        True,
        description="Sample forward starts from all free cells (ordinary initial distribution).",
    )
    min_start_distance: PositiveInt = Field(
        4, description="With random_start: minimum BFS distance of a start cell from the goal."
    )
    observation: Literal["coordinates", "onehot"] = Field(
        "onehot", description="Grid maze observation encoding (see GridMazeEnv)."
    )
    num_envs_per_env_runner: PositiveInt = Field(8, description="Vectorised envs per EnvRunner.")

    @field_validator("name")
    @classmethod
    def _known_env(cls, value: str) -> str:
        known = available_envs()
        if value not in known:
            raise ValueError(f"unknown env {value!r}; allowed: {', '.join(known)}")
        return value


class SACConfig(_Section):
    """Soft Actor-Critic options (Haarnoja et al. 2018; §VI.E), shared by RLPD."""

    actor_lr: Annotated[float, Field(gt=0.0)] = 3e-4
    critic_lr: Annotated[float, Field(gt=0.0)] = 3e-4
    alpha_lr: Annotated[float, Field(gt=0.0)] = 3e-4
    initial_alpha: Annotated[float, Field(gt=0.0)] = 1.0
    target_entropy: float | Literal["auto"] = "auto"
    tau: Annotated[float, Field(gt=0.0, le=1.0)] = 0.005
    n_step: PositiveInt = 1
    train_batch_size: PositiveInt = 256
    replay_capacity: PositiveInt = 100_000
    learning_starts: Annotated[int, Field(ge=0)] = 1000
    training_intensity: Annotated[float, Field(gt=0.0)] | None = Field(
        None, description="Replayed / sampled steps ratio; None = RLlib's natural ratio."
    )
    policy_penalty: bool = Field(
        True,
        description="§VI.E: add P_total to the policy objective (expected unused-action term "
        "under π); the reward term is always there when the penalty is on.",
    )


class RLPDConfig(_Section):
    """RLPD: SAC with symmetric demo/online sampling and a LayerNorm critic ensemble."""

    critic_ensemble_size: Annotated[int, Field(ge=2)] = 10
    critic_subset_size: PositiveInt = Field(2, description="Q targets: min over a random subset.")
    demo_fraction: UnitInterval = Field(0.5, description="Share of each batch from demos.")
    num_demos: PositiveInt = 20
    utd_ratio: PositiveInt = Field(10, description="Critic updates per sampled batch.")
    layer_norm: bool = True

    @model_validator(mode="after")
    def _subset_fits(self) -> RLPDConfig:
        if self.critic_subset_size > self.critic_ensemble_size:
            raise ValueError(
                f"critic_subset_size ({self.critic_subset_size}) must not exceed "
                f"critic_ensemble_size ({self.critic_ensemble_size})"
            )
        return self


class LagrangianConfig(_Section):
    """PPO-Lagrangian (§VI.A baseline): max J_r s.t. J_c ≤ d, with a learned multiplier."""

    cost_limit: NonNegative = Field(0.0, description="d: allowed expected episode penalty cost.")
    multiplier_lr: Annotated[float, Field(gt=0.0)] = 0.05
    initial_multiplier: NonNegative = 0.0
    multiplier_max: Annotated[float, Field(gt=0.0)] = 100.0


class KLTargetConfig(_Section):
    """π_target of the β·KL term: a policy fit to demonstrations by behaviour cloning."""

    num_demos: PositiveInt = 20
    bc_epochs: PositiveInt = 200
    bc_lr: Annotated[float, Field(gt=0.0)] = 1e-3


class AlgorithmConfig(_Section):
    """RL algorithm and its optimisation hyper-parameters (paper defaults, §V)."""

    name: str = Field("ppo", description=f"One of: {', '.join(ALGORITHM_NAMES)}.")
    lr: Annotated[float, Field(gt=0.0)] = 1e-3
    gamma: Annotated[float, Field(gt=0.0, le=1.0)] = 0.99
    gae_lambda: UnitInterval = 0.95
    train_batch_size: PositiveInt = 2000
    minibatch_size: PositiveInt = 256
    num_epochs: PositiveInt = 8
    entropy_coeff: NonNegative = 0.01
    clip_param: Annotated[float, Field(gt=0.0)] = 0.2
    vf_loss_coeff: NonNegative = 1.0
    vf_clip_param: Annotated[float, Field(gt=0.0)] = Field(
        10.0, description="PPO: clip of the squared value error (RLlib's default 10)."
    )
    hidden_sizes: list[PositiveInt] = Field(default_factory=lambda: [64, 64])
    vf_share_layers: bool = Field(
        False,
        description="PPO: actor and critics share one encoder. Off: the critic trunk is shared "
        "only by V_F and V_R (§III.C).",
    )
    num_env_runners: Annotated[int, Field(ge=0)] = 0
    sac: SACConfig = Field(default_factory=SACConfig)
    rlpd: RLPDConfig = Field(default_factory=RLPDConfig)
    lagrangian: LagrangianConfig = Field(default_factory=LagrangianConfig)
    kl_target: KLTargetConfig = Field(default_factory=KLTargetConfig)

    @field_validator("name")
    @classmethod
    def _known_algorithm(cls, value: str) -> str:
        if value not in ALGORITHM_NAMES:
            raise ValueError(f"unknown algorithm {value!r}; allowed: {', '.join(ALGORITHM_NAMES)}")
        return value

    @model_validator(mode="after")
    def _minibatch_fits(self) -> AlgorithmConfig:
        if self.minibatch_size > self.train_batch_size:
            raise ValueError(
                f"minibatch_size ({self.minibatch_size}) must not exceed "
                f"train_batch_size ({self.train_batch_size})"
            )
        return self


class PenaltyConfig(_Section):
    """Penalty weights and the deviation / unused-action terms (§III.B–C, §IV, §VI.D)."""

    enabled: bool = Field(False, description="Penalty switch of Table I (off: ρ is treated as 0).")
    rho: NonNegative = Field(0.01, description="ρ: weight of P_total in the adjusted reward.")
    omega_f: NonNegative = Field(0.5, description="ω_F: weight of forward-episode penalties.")
    omega_r: NonNegative = Field(0.5, description="ω_R: weight of reverse-episode penalties.")
    omega_dev: NonNegative = Field(0.7, description="ω_dev: weight of the deviation term (§V).")
    omega_unused: NonNegative = Field(0.3, description="ω_unused: weight of the unused term (§V).")
    c_unused: NonNegative = Field(1.0, description="C_unused: cost of one unused action.")
    norm: Literal["squared", "l2"] = Field("l2", description="§III.B squared / §VI.D L2.")
    threshold: NonNegative | None = Field(None, description="h: deviations below h cost nothing.")
    reduce: Literal["sum", "mean"] = Field("sum", description="Episode value of deviations.")
    unused_mode: Literal["off_reference", "coverage", "none"] = Field(
        "off_reference",
        description="off_reference: per step a_t ∉ A*_t (§VI.D); "
        "coverage: never-taken actions (§III.D).",
    )
    beta: NonNegative | None = Field(
        None,
        description=f"β: weight of KL(π‖π_target); 0 disables it. None: {DEFAULT_PPO_KL_BETA} "
        "for ppo_kl, 0 otherwise.",
    )


class CurriculumConfig(_Section):
    """Bidirectional learning: start mixture λ and value-head mixture α (§III.C, Fig. 6)."""

    bidirectional: bool = Field(False, description="Bidirectional switch of Table I.")
    forward_fraction: UnitInterval = Field(
        0.5,
        description="λ of q_c = λ q_F + (1 − λ) q_R: share of episodes started forward "
        "(the rest start in reverse). Only used when bidirectional is on.",
    )
    alpha: UnitInterval = Field(0.5, description="α of V_C = α V_F + (1 − α) V_R.")


class Distribution(_Section):
    """One search-space entry (Ray Tune sampling functions)."""

    type: Literal["uniform", "loguniform", "quniform", "randint", "choice"]
    low: float | None = None
    high: float | None = None
    q: Annotated[float, Field(gt=0.0)] | None = None
    values: list[Any] | None = None

    @model_validator(mode="after")
    def _consistent(self) -> Distribution:
        if self.type == "choice":
            if not self.values:
                raise ValueError("'choice' needs a non-empty 'values' list")
            return self
        if self.low is None or self.high is None:
            raise ValueError(f"{self.type!r} needs both 'low' and 'high'")
        if self.low > self.high:
            raise ValueError(f"low ({self.low}) must not exceed high ({self.high})")
        if self.type == "loguniform" and self.low <= 0:
            raise ValueError(f"'loguniform' needs low > 0, got {self.low}")
        if self.type == "quniform" and self.q is None:
            raise ValueError("'quniform' needs 'q'")
        return self


class TuneConfig(_Section):
    """Search over penalty weights with Ray Tune.

    Validated with every config so files can already carry it; the command that reads it,
    ``bidirpen tune``, arrives with the tune issue (#5) and does not exist yet.
    """

    num_samples: PositiveInt = 8
    max_concurrent_trials: PositiveInt = 2
    metric: str = "evaluation/success_rate"
    mode: Literal["max", "min"] = "max"
    search_space: dict[str, Distribution] = Field(default_factory=dict)


class TrackingConfig(_Section):
    """Where results are recorded (MLflow)."""

    enabled: bool = True
    tracking_uri: str = Field("sqlite:///mlflow.db", description="MLflow store or server URI.")
    experiment_name: str = "bidirpen"


class StopConfig(_Section):
    """When training stops (whichever comes first)."""

    env_steps: PositiveInt = 60_000
    iterations: PositiveInt | None = None


class EvaluationConfig(_Section):
    """The experiment protocol's evaluation (DESIGN.md: 100 episodes, deterministic policy)."""

    episodes: PositiveInt = 100
    deterministic: bool = True
    seed: Annotated[int, Field(ge=0)] = 10_000


class ExperimentConfig(_Section):
    """A whole experiment: what `bidirpen train` (and later `tune` / `ablate`) consume."""

    name: str = "experiment"
    seed: Annotated[int, Field(ge=0)] = 0
    env: EnvConfig = Field(default_factory=EnvConfig)
    algorithm: AlgorithmConfig = Field(default_factory=AlgorithmConfig)
    penalty: PenaltyConfig = Field(default_factory=PenaltyConfig)
    curriculum: CurriculumConfig = Field(default_factory=CurriculumConfig)
    stop: StopConfig = Field(default_factory=StopConfig)
    evaluation: EvaluationConfig = Field(default_factory=EvaluationConfig)
    tune: TuneConfig = Field(default_factory=TuneConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)

    @model_validator(mode="after")
    def _algorithm_needs(self) -> ExperimentConfig:
        if self.algorithm.name == "ppo_kl" and self.penalty.beta == 0:
            raise ValueError("algorithm 'ppo_kl' needs penalty.beta > 0 (the KL weight β)")
        return self

    @property
    def beta(self) -> float:
        """β of the KL term: ``penalty.beta``, or its algorithm default when unset."""
        if self.penalty.beta is not None:
            return self.penalty.beta
        return DEFAULT_PPO_KL_BETA if self.algorithm.name == "ppo_kl" else 0.0

    @property
    def variant(self) -> str:
        """The Table I configuration these switches select."""
        switches = (self.penalty.enabled, self.curriculum.bidirectional)
        return next(name for name, value in VARIANTS.items() if value == switches)
