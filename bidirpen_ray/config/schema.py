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

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)

from bidirpen_ray import metrics
from bidirpen_ray.config.catalogue import (
    ALGORITHM_NAMES,
    CATALOGUE,
    DEMO_USE_SWITCH,
    MANISKILL,
    AlgorithmEntry,
    algorithm_entry,
    stateful_names,
)
from bidirpen_ray.envs.batched import check_batched_layout
from bidirpen_ray.envs.registry import get_entry, is_known_env, unknown_env_message
from bidirpen_ray.specs import CurriculumSettings, KLTargetSettings, PenaltySpec

NonNegative = Annotated[float, Field(ge=0.0)]
UnitInterval = Annotated[float, Field(ge=0.0, le=1.0)]
PositiveInt = Annotated[int, Field(gt=0)]

#: Demos generated into ``env.demo_dir`` when ``env.num_demos`` is unset.
DEFAULT_GENERATED_DEMOS = 20

#: The algorithms whose β defaults to more than 0, for the help text of ``penalty.beta``.
_DEFAULT_BETAS = ", ".join(
    f"{e.default_beta} for {e.name}" for e in CATALOGUE.values() if e.default_beta
)

#: PPO's initial log σ on continuous-action (ManiSkill) tasks under ``initial_log_std: auto``:
#: σ ≈ 0.2 on the [-1, 1] action box (docs/method.md "PPO: dual value heads", paragraph
#: "Initial σ on ManiSkill").
CONTINUOUS_INITIAL_LOG_STD = -1.6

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
    """The task and how its episodes start (§III.A grid maze; ManiSkill3 tasks, §V).

    Grid-maze options: ``random_start``, ``min_start_distance``, ``observation``. ManiSkill options:
    ``control_mode``, ``reward_mode``, ``sim_backend``, ``deviation_features``; each family
    ignores the other's. Both: ``demos``, ``num_demos``, ``demo_dir`` (the one demo dataset).
    """

    name: str = Field(
        "GridMaze-8x8-v0",
        description="Registered env name (`bidirpen envs`) or any ManiSkill3 task id.",
    )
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
    num_envs_per_env_runner: PositiveInt = Field(
        8,
        description="Envs per EnvRunner: RLlib's vector of single envs (vectorize: per_env), or "
        "the sub-envs of one batched ManiSkill simulator (vectorize: batched).",
    )
    vectorize: Literal["per_env", "batched"] = Field(
        "per_env",
        description="per_env: RLlib vectorises single envs (gymnasium's SyncVectorEnv); batched: "
        "one ManiSkill simulator with num_envs_per_env_runner sub-envs behind RLlib's vector "
        "entry point (the GPU simulator's parallel envs; on the CPU simulator one sub-env).",
    )
    control_mode: str = Field(
        "pd_joint_delta_pos", description="ManiSkill controller (e.g. pd_ee_delta_pose)."
    )
    reward_mode: Literal["sparse", "dense"] = Field(
        "sparse", description="ManiSkill: 1 on success (sparse) or the task's dense reward."
    )
    terminate_on_success: bool = Field(
        True,
        description="ManiSkill training episodes end on success (default); false: they run to "
        "the time limit (ManiSkill's ignore_terminations). Its dense reward pays the most per step "
        "on success, so with termination and a discount, staying beside the goal can pay more. "
        "The protocol's evaluation always ends on success.",
    )
    sim_backend: Literal["cpu", "gpu"] = Field(
        "cpu", description="ManiSkill simulator; 'gpu' needs CUDA."
    )
    deviation_features: list[str] | None = Field(
        None,
        description="ManiSkill: named features φ(s) of the deviation term (e.g. tcp_pos, "
        "obj_pos); None: the task's defaults (`bidirpen envs`).",
    )
    demos: str | None = Field(
        None,
        description="Demo .h5 (ManiSkill trajectory format): reverse starts, references, "
        "ppo_kl's π_target, RLPD's offline half; None: generated into demo_dir on first use "
        "(ManiSkill: motion planning, grid: BFS).",
    )
    num_demos: PositiveInt | None = Field(
        None,
        description="The run's one demo count: every consumer (reverse starts, references, "
        "π_target, RLPD's offline half, DP's training set, TD-MPC2's replay seed) reads the first "
        "num_demos demos of the file. None: all of env.demos, or "
        f"{DEFAULT_GENERATED_DEMOS} generated. A generated cache holding fewer is extended.",
    )
    demo_dir: str = Field(".bidirpen/demos", description="Where generated demos are cached.")

    @field_validator("name")
    @classmethod
    def _known_env(cls, value: str) -> str:
        if not is_known_env(value):
            raise ValueError(unknown_env_message(value))
        return value

    @model_validator(mode="after")
    def _simulator_fits(self) -> EnvConfig:
        if self.vectorize == "batched":
            if get_entry(self.name).family != "maniskill":
                raise ValueError(
                    f"env.vectorize: batched runs one ManiSkill simulator with parallel sub-envs; "
                    f"{self.name!r} is not a ManiSkill task: use env.vectorize: per_env"
                )
            check_batched_layout(self.sim_backend, self.num_envs_per_env_runner)
        return self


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
    critic_hidden_sizes: list[PositiveInt] | None = Field(
        None, description="The critics' hidden widths; None: algorithm.hidden_sizes."
    )
    demo_fraction: UnitInterval = Field(0.5, description="Share of each batch from demos.")
    utd_ratio: Annotated[float, Field(gt=0.0)] = Field(
        1.0,
        description="Gradient (critic) steps per sampled env step; fractional ratios carry over "
        "(0.5: one step per two env steps).",
    )
    actor_update_every: PositiveInt = Field(
        1, description="The actor and the temperature update on every k-th critic step."
    )
    backup_entropy: bool = Field(
        False, description="Subtract α log π(a'|s') in the critic target (RFCL: off)."
    )
    distill_weight: NonNegative = Field(
        0.0,
        description="β of §VI.B's distillation term KL(π_teacher ‖ π_θ) in the actor loss, "
        "read with the demonstrator as teacher: β · mean over the batch's demo rows of "
        "−log π_θ(a_demo | s). 0: RLPD/RFCL's actor loss only.",
    )
    layer_norm: bool = True

    @model_validator(mode="after")
    def _subset_fits(self) -> RLPDConfig:
        if self.critic_subset_size > self.critic_ensemble_size:
            raise ValueError(
                f"critic_subset_size ({self.critic_subset_size}) must not exceed "
                f"critic_ensemble_size ({self.critic_ensemble_size})"
            )
        if self.distill_weight > 0 and self.demo_fraction == 0:
            raise ValueError(
                f"distill_weight ({self.distill_weight}) needs demo rows in each batch: "
                "set demo_fraction > 0, or distill_weight to 0"
            )
        return self


class DiffusionPolicySettings(_Section):
    """Diffusion Policy (Chi et al. 2023; §VI.C): DDPM over action chunks from the demos.

    Defaults: Chi et al.'s horizons (2 / 8 / 16) and schedule (100 squared-cosine steps), a UNet
    sized for 2 CPU cores ([32, 64, 128] instead of ManiSkill's [64, 128, 256]; docs/method.md
    "Diffusion Policy", paragraph "CPU-sized defaults").
    """

    obs_horizon: PositiveInt = Field(
        2, description="T_o: observations the chunk is conditioned on."
    )
    action_horizon: PositiveInt = Field(8, description="T_a: actions executed per sampled chunk.")
    prediction_horizon: PositiveInt = Field(16, description="T_p: actions predicted per chunk.")
    num_diffusion_steps: PositiveInt = Field(100, description="T of the DDPM training schedule.")
    num_inference_steps: PositiveInt = Field(10, description="DDIM steps per sampled chunk.")
    down_dims: list[PositiveInt] = Field(
        default_factory=lambda: [32, 64, 128], description="The UNet's widths per level."
    )
    step_embed_dim: PositiveInt = Field(64, description="Diffusion-step embedding size (even).")
    kernel_size: PositiveInt = Field(5, description="The UNet's convolution kernel (odd).")
    n_groups: PositiveInt = Field(8, description="GroupNorm groups (divides every width).")
    lr: Annotated[float, Field(gt=0.0)] = Field(1e-4, description="AdamW learning rate.")
    weight_decay: NonNegative = Field(1e-6, description="AdamW weight decay.")
    batch_size: PositiveInt = Field(128, description="Windows per gradient step.")
    ema_power: Annotated[float, Field(gt=0.0)] = Field(
        0.75, description="EMA warm-up: decay = min(1 − (1 + step)^−power, 0.9999)."
    )
    aux_temperature: Annotated[float, Field(gt=0.0)] = Field(
        0.05,
        description="κ of the auxiliary term σ((‖x̂_0 − a*‖_∞ − tol) / κ), action units "
        "(penalty on only).",
    )
    self_imitation: bool = Field(
        True,
        description="Sample rollouts each iteration and add the successful ones to the "
        "training set (every Table I configuration); false: plain DP on the demos alone "
        "(the reference row; needs stop.iterations).",
    )
    gradient_steps_per_iteration: PositiveInt = Field(100, description="Per train() call.")
    rollout_steps_per_iteration: PositiveInt = Field(
        100, description="Self-imitation: env steps sampled per iteration (whole episodes)."
    )
    rollout_capacity: PositiveInt = Field(
        100_000, description="Self-imitation: rollout windows kept (oldest dropped first)."
    )

    @model_validator(mode="after")
    def _network_fits(self) -> DiffusionPolicySettings:
        if self.obs_horizon - 1 + self.action_horizon > self.prediction_horizon:
            raise ValueError(
                f"obs_horizon - 1 + action_horizon ({self.obs_horizon - 1 + self.action_horizon})"
                f" must not exceed prediction_horizon ({self.prediction_horizon})"
            )
        if not self.down_dims:
            raise ValueError("down_dims needs at least one width")
        downsampling = 2 ** (len(self.down_dims) - 1)
        if self.prediction_horizon % downsampling:
            raise ValueError(
                f"prediction_horizon ({self.prediction_horizon}) must be divisible by "
                f"2 ** (len(down_dims) - 1) = {downsampling}"
            )
        if any(width % self.n_groups for width in self.down_dims):
            raise ValueError(
                f"every down_dims width must be divisible by n_groups ({self.n_groups})"
            )
        if self.num_inference_steps > self.num_diffusion_steps:
            raise ValueError(
                f"num_inference_steps ({self.num_inference_steps}) must not exceed "
                f"num_diffusion_steps ({self.num_diffusion_steps})"
            )
        if self.step_embed_dim % 2:
            raise ValueError(f"step_embed_dim must be even, got {self.step_embed_dim}")
        if self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {self.kernel_size}")
        return self


class TDMPC2Settings(_Section):
    """TD-MPC2 (Hansen et al. 2024; §VI.D): a latent world model, MPPI planning.

    Defaults: Hansen et al.'s losses, horizon and optimiser with a small model, a quarter of
    their MPPI samples and 4 of their 6 MPPI iterations for 2 CPU cores (docs/method.md
    "TD-MPC2", paragraph "Sizes for CPU"); their 5M model is ``latent_dim: 512, enc_dim: 256,
    mlp_dim: 512, activation: mish`` with ``iterations: 6, num_samples: 512, num_elites: 64,
    num_pi_trajs: 24``.
    """

    latent_dim: PositiveInt = Field(64, description="Latent size (a multiple of simnorm_dim).")
    enc_dim: PositiveInt = Field(128, description="The encoder's hidden width.")
    mlp_dim: PositiveInt = Field(128, description="Hidden width of dynamics, reward, Q, policy.")
    simnorm_dim: PositiveInt = Field(8, description="SimNorm's group size.")
    num_q: Annotated[int, Field(ge=2)] = Field(5, description="Q heads (per direction).")
    num_bins: Annotated[int, Field(ge=2)] = Field(101, description="Two-hot bins (symlog).")
    activation: Literal["silu", "mish"] = Field(
        "silu", description="Hidden activation (Hansen et al.: mish; ~11x slower on CPU)."
    )
    horizon: int = Field(3, description="H: planning and training horizon (>= 1).")
    iterations: int = Field(4, description="MPPI iterations per step (>= 1; Hansen et al.: 6).")
    num_samples: int = Field(128, description="MPPI action sequences per iteration (>= 1).")
    num_elites: int = Field(16, description="MPPI elites (1 … num_samples).")
    num_pi_trajs: Annotated[int, Field(ge=0)] = Field(
        6, description="Of the samples, sequences from the policy prior."
    )
    temperature: Annotated[float, Field(gt=0.0)] = Field(0.5, description="MPPI temperature.")
    min_std: Annotated[float, Field(gt=0.0)] = Field(0.05, description="MPPI σ floor.")
    max_std: Annotated[float, Field(gt=0.0)] = Field(2.0, description="MPPI σ at the start.")
    lr: Annotated[float, Field(gt=0.0)] = Field(3e-4, description="Adam learning rate.")
    enc_lr_scale: Annotated[float, Field(gt=0.0)] = Field(0.3, description="Encoder lr factor.")
    batch_size: PositiveInt = Field(256, description="Sub-trajectories per gradient update.")
    utd_ratio: float = Field(1.0, description="Gradient updates per env step (> 0).")
    seed_steps: PositiveInt = Field(
        1000, description="Env steps of uniform actions before planning and learning start."
    )
    buffer_capacity: PositiveInt = Field(1_000_000, description="Env steps kept in the replay.")
    rollout_steps_per_iteration: PositiveInt = Field(
        200, description="Env steps sampled per train() call."
    )
    seed_demos: bool = Field(
        False, description="Add the run's demos (env.num_demos) to the replay before training."
    )
    consistency_coef: NonNegative = 20.0
    reward_coef: NonNegative = 0.1
    value_coef: NonNegative = 0.1
    entropy_coef: NonNegative = 1e-4
    rho: Annotated[float, Field(gt=0.0, le=1.0)] = Field(
        0.5, description="Decay of the loss over the horizon (not the penalty's ρ)."
    )
    tau: Annotated[float, Field(gt=0.0, le=1.0)] = Field(
        0.01, description="EMA rate of the target Q heads."
    )

    @model_validator(mode="after")
    def _planner_fits(self) -> TDMPC2Settings:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {self.num_samples}")
        if not 1 <= self.num_elites <= self.num_samples:
            raise ValueError(
                f"num_elites must lie in [1, num_samples = {self.num_samples}], got "
                f"{self.num_elites}"
            )
        if self.num_pi_trajs > self.num_samples:
            raise ValueError(
                f"num_pi_trajs ({self.num_pi_trajs}) must not exceed num_samples "
                f"({self.num_samples})"
            )
        if self.min_std > self.max_std:
            raise ValueError(f"min_std ({self.min_std}) must not exceed max_std ({self.max_std})")
        if self.latent_dim % self.simnorm_dim:
            raise ValueError(
                f"latent_dim ({self.latent_dim}) must be a multiple of simnorm_dim "
                f"({self.simnorm_dim})"
            )
        if self.utd_ratio <= 0:
            raise ValueError(f"utd_ratio must be > 0, got {self.utd_ratio}")
        if self.seed_steps < self.horizon:
            raise ValueError(f"seed_steps ({self.seed_steps}) must be >= horizon ({self.horizon})")
        return self


class LagrangianConfig(_Section):
    """PPO-Lagrangian (§VI.A baseline): max J_r s.t. J_c ≤ d, with a learned multiplier."""

    cost_limit: NonNegative = Field(0.0, description="d: allowed expected episode penalty cost.")
    multiplier_lr: Annotated[float, Field(gt=0.0)] = 0.05
    initial_multiplier: NonNegative = 0.0
    multiplier_max: Annotated[float, Field(gt=0.0)] = 100.0


class AlgorithmSettings(_Section):
    """RL algorithm and its optimisation hyper-parameters (paper defaults, §V).

    Named ``...Settings``, not ``...Config``: RLlib's ``AlgorithmConfig`` is what
    :mod:`bidirpen_ray.runtime.bridge` builds from it.
    """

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
    initial_log_std: float | Literal["auto"] | None = Field(
        "auto",
        description="PPO, continuous actions: a state-independent Gaussian log σ starting at "
        "this value, and the mean head initialised near 0 (last layer x 0.01); None keeps "
        f"RLlib's state-dependent σ (starts near 1) and its default init; 'auto': "
        f"{CONTINUOUS_INITIAL_LOG_STD} on ManiSkill tasks (continuous), None on the grid.",
    )
    num_env_runners: Annotated[int, Field(ge=0)] = Field(
        0,
        description="Remote EnvRunner actors (1 CPU each); 0 samples in the trial's own process.",
    )
    num_learners: Annotated[int, Field(ge=0)] = Field(
        0,
        description="Remote Learner actors (1 CPU each); 0 updates in the trial's own process.",
    )
    num_gpus_per_learner: NonNegative = Field(
        0.0,
        description="GPUs for each Learner (the local one when num_learners is 0); > 0 needs "
        "CUDA. With env.sim_backend: gpu the simulator shares the card.",
    )
    sampling_connectors: Literal["auto", "lean", "rllib"] = Field(
        "auto",
        description="EnvRunner connector pipelines. lean: one piece each way (newest "
        "observations to a tensor; sample, unsquash) for stateless modules, the same episodes "
        "as RLlib's defaults with less per-step overhead; rllib: RLlib's default pipelines; "
        f"auto: lean except for the stateful {', '.join(stateful_names())}.",
    )
    env_runner_restart_delay_s: NonNegative = Field(
        5.0,
        description="A remote EnvRunner that died (its env raised, its process or node died) is "
        "recreated after this many seconds and training goes on; the curriculum state is pushed "
        "to it (RLlib's restart_failed_env_runners; its default delay is 60 s).",
    )
    sac: SACConfig = Field(default_factory=SACConfig)
    rlpd: RLPDConfig = Field(default_factory=RLPDConfig)
    dp: DiffusionPolicySettings = Field(default_factory=DiffusionPolicySettings)
    tdmpc2: TDMPC2Settings = Field(default_factory=TDMPC2Settings)
    lagrangian: LagrangianConfig = Field(default_factory=LagrangianConfig)
    kl_target: KLTargetSettings = Field(default_factory=KLTargetSettings)

    @field_validator("name")
    @classmethod
    def _known_algorithm(cls, value: str) -> str:
        algorithm_entry(value)
        return value

    @model_validator(mode="after")
    def _sampling_path_fits(self) -> AlgorithmSettings:
        if self.sampling_connectors == "lean" and CATALOGUE[self.name].stateful:
            raise ValueError(
                f"sampling_connectors: lean serves stateless RLModules; {self.name} carries a "
                "state between env steps (STATE_IN/STATE_OUT), which only RLlib's default "
                "pipelines move: use sampling_connectors: auto or rllib"
            )
        return self

    @model_validator(mode="after")
    def _minibatch_fits(self) -> AlgorithmSettings:
        if self.minibatch_size > self.train_batch_size:
            raise ValueError(
                f"minibatch_size ({self.minibatch_size}) must not exceed "
                f"train_batch_size ({self.train_batch_size})"
            )
        return self


class PenaltyConfig(PenaltySpec):
    """The ``penalty`` section: the penalty's weights and terms (:class:`PenaltySpec`, §III.B–C,
    §IV, §VI.D) plus Table I's switch and β."""

    enabled: bool = Field(False, description="Penalty switch of Table I (off: ρ is treated as 0).")
    beta: NonNegative | None = Field(
        None,
        description="β: weight of KL(π‖π_target); 0 disables it. None: the algorithm's default "
        f"({_DEFAULT_BETAS}, 0 otherwise).",
    )

    def spec(self) -> PenaltySpec:
        """This section as the frozen :class:`~bidirpen_ray.specs.PenaltySpec` that the penalty
        wrapper, the learner connectors and the learners read (``enabled`` and ``beta`` aside:
        see :meth:`ExperimentConfig.penalty_spec` and :attr:`ExperimentConfig.beta`)."""
        return PenaltySpec.of(self)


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


class Objective(_Section):
    """One objective of a multi-objective search."""

    metric: str
    mode: Literal["max", "min"]


class TuneConfig(_Section):
    """``bidirpen tune``: Ray Tune + Optuna (seeded TPE) over any config field (§V weights).

    ``search_space`` maps dotted config fields (``penalty.rho``, ``curriculum.alpha`` ...) to
    distributions; every bound must itself be a valid value of its field.
    """

    num_samples: PositiveInt = 8
    max_concurrent_trials: PositiveInt = 2
    metric: str = Field(
        metrics.SCORE,
        description=f"Trial metric: '{metrics.SCORE}' is the protocol's evaluation success rate "
        "at the end of a trial (the training success rate before, for ASHA).",
    )
    mode: Literal["max", "min"] = "max"
    objectives: list[Objective] | None = Field(
        None,
        description="Multi-objective search instead of metric/mode, e.g. [{metric: score, "
        "mode: max}, {metric: penalty_cost, mode: min}]; Optuna's TPE keeps the Pareto front, "
        "ASHA is off (it needs one metric).",
    )
    search_space: dict[str, Distribution] = Field(default_factory=dict)
    scheduler: Literal["asha", "fifo"] = Field("asha", description="ASHA early stopping or none.")
    grace_period: PositiveInt = Field(3, description="ASHA: iterations before a trial can stop.")
    reduction_factor: Annotated[float, Field(gt=1.0)] = 3.0
    max_failures: Annotated[int, Field(ge=0)] = Field(
        1, description="Retries of a failing trial (Tune FailureConfig)."
    )
    checkpoint_every: PositiveInt = Field(
        5, description="Trial checkpoint every n iterations (and at the end), for --resume."
    )
    checkpoints_to_keep: Annotated[int, Field(ge=2)] | None = Field(
        3,
        description="Newest checkpoints kept per trial (older ones are deleted; null keeps "
        "all). At least 2, so a checkpoint cut short falls back to the one before; off-policy "
        "checkpoints hold the replay (tens of MB each on ManiSkill).",
    )
    storage_path: str = Field(
        "ray_results", description="Tune experiment folder (shared storage on clusters)."
    )
    preempt_grace_s: Annotated[float, Field(gt=0)] = Field(
        120.0,
        description="On SIGUSR1 (Slurm's warning before a time limit), how long running trials "
        "get to checkpoint before the job stops; keep it below the sbatch --signal lead time.",
    )

    @model_validator(mode="after")
    def _objectives_are_several(self) -> TuneConfig:
        if self.objectives is not None and len(self.objectives) < 2:
            raise ValueError("objectives needs at least two entries (else use metric and mode)")
        return self


class AblationConfig(_Section):
    """``bidirpen ablate``: algorithms × the four Table I configurations × seeds, one Tune run."""

    algorithms: list[str] = Field(default_factory=lambda: ["ppo"])
    variants: list[str] = Field(default_factory=lambda: list(VARIANTS))
    seeds: list[Annotated[int, Field(ge=0)]] = Field(default_factory=lambda: [0, 1, 2])
    max_concurrent_trials: PositiveInt = 2

    @field_validator("algorithms", "variants")
    @classmethod
    def _known_names(cls, value: list[str], info: ValidationInfo) -> list[str]:
        allowed = ALGORITHM_NAMES if info.field_name == "algorithms" else tuple(VARIANTS)
        if not value or any(v not in allowed for v in value):
            raise ValueError(f"{info.field_name} must be a non-empty list of {list(allowed)}")
        return value

    @field_validator("seeds")
    @classmethod
    def _some_seeds(cls, value: list[int]) -> list[int]:
        if not value or len(set(value)) != len(value):
            raise ValueError("seeds must be a non-empty list of distinct integers")
        return value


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
    """The experiment protocol's evaluation (§V: 100 episodes; docs/method.md
    "Evaluation protocol")."""

    episodes: PositiveInt = 100
    deterministic: bool = True
    seed: Annotated[int, Field(ge=0)] = 10_000
    interval_env_steps: PositiveInt | None = Field(
        None,
        description="Also evaluate during training, each time this many more env steps were "
        "sampled (the learning curve; steps and minutes to a success target). None: only at "
        "the end.",
    )
    interval_iterations: PositiveInt | None = Field(
        None,
        description="Also evaluate during training every this many iterations (for runs that "
        "sample no env steps: plain Diffusion Policy). None: by env steps only.",
    )
    interval_episodes: PositiveInt = Field(
        20, description="Episodes of each evaluation during training (same protocol)."
    )


class ExperimentConfig(_Section):
    """A whole experiment: what `bidirpen train` (and later `tune` / `ablate`) consume."""

    name: str = "experiment"
    seed: Annotated[int, Field(ge=0)] = 0
    env: EnvConfig = Field(default_factory=EnvConfig)
    algorithm: AlgorithmSettings = Field(default_factory=AlgorithmSettings)
    penalty: PenaltyConfig = Field(default_factory=PenaltyConfig)
    curriculum: CurriculumSettings = Field(default_factory=CurriculumSettings)
    stop: StopConfig = Field(default_factory=StopConfig)
    evaluation: EvaluationConfig = Field(default_factory=EvaluationConfig)
    tune: TuneConfig = Field(default_factory=TuneConfig)
    ablation: AblationConfig = Field(default_factory=AblationConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)

    @model_validator(mode="after")
    def _algorithm_needs(self) -> ExperimentConfig:
        """The algorithm's own rules (its catalogue entry) against the rest of the experiment."""
        entry = CATALOGUE[self.algorithm.name]
        name = entry.name
        family = get_entry(self.env.name).family
        if not entry.supports(family):
            raise ValueError(entry.refusal(self.env.name, family))
        if entry.requires_beta and self.penalty.beta == 0:
            raise ValueError(f"algorithm {name!r} needs penalty.beta > 0 (the KL weight β)")
        if entry.stock and (self.penalty.enabled or self.curriculum.bidirectional):
            raise ValueError(
                f"algorithm {name!r} is RLlib's own algorithm, the stock reference "
                "row: it takes no penalty and no curriculum (set penalty.enabled: false and "
                "curriculum.bidirectional: false, i.e. --variant baseline; use sac or rlpd for "
                "the other configurations)"
            )
        if entry.demos_as_sparse_episodes and family == MANISKILL and self.reads_own_demos:
            self._sparse_reward_fits()
        if not self.samples_env_steps and self.stop.iterations is None:
            raise ValueError(
                f"algorithm.{entry.samples_env_steps_setting}: false samples no env steps, so "
                "stop.env_steps never ends the run: set stop.iterations (each iteration is "
                f"algorithm.{entry.sections[0]}.gradient_steps_per_iteration gradient steps)"
            )
        if entry.one_step_replay and self.algorithm.sac.n_step != 1:
            raise ValueError(
                f"algorithm {name!r} replays one-step transitions: algorithm.sac.n_step must be "
                f"1, got {self.algorithm.sac.n_step}"
            )
        return self

    def _sparse_reward_fits(self) -> None:
        entry = CATALOGUE[self.algorithm.name]
        if self.env.reward_mode != "sparse":
            switch = DEMO_USE_SWITCH.get(entry.demo_use)
            raise ValueError(
                f"algorithm {entry.name!r} reads its ManiSkill demos as episodes of the training "
                "env with the task's sparse reward, so env.reward_mode must be 'sparse' (got "
                f"{self.env.reward_mode!r})" + (f"; or set {switch}" if switch else "")
            )

    @property
    def reads_own_demos(self) -> bool:
        """Whether the algorithm reads the demos for its own use (its catalogue ``demo_use``:
        π_target when β > 0, RLPD's demo batches, DP's training set, TD-MPC2's replay seed),
        besides the curriculum's starts and the penalty's references."""
        use = CATALOGUE[self.algorithm.name].demo_use
        if use == "kl_target":
            return self.beta > 0
        if use == "offline_batches":
            return self.algorithm.rlpd.demo_fraction > 0
        if use == "replay_seed":
            return self.algorithm.tdmpc2.seed_demos
        return use == "imitation"

    @property
    def entry(self) -> AlgorithmEntry:
        """The catalogue entry of ``algorithm.name``: what the algorithm is."""
        return CATALOGUE[self.algorithm.name]

    @property
    def samples_env_steps(self) -> bool:
        """Whether a run samples env steps (all but plain Diffusion Policy on its demos)."""
        setting = CATALOGUE[self.algorithm.name].samples_env_steps_setting
        if setting is None:
            return True
        section, _, field = setting.partition(".")
        return bool(getattr(getattr(self.algorithm, section), field))

    @property
    def beta(self) -> float:
        """β of the KL term: ``penalty.beta``, or its algorithm default when unset."""
        if self.penalty.beta is not None:
            return self.penalty.beta
        return CATALOGUE[self.algorithm.name].default_beta

    def penalty_spec(self) -> PenaltySpec | None:
        """The run's :class:`~bidirpen_ray.specs.PenaltySpec`, ``None`` with the penalty off."""
        return self.penalty.spec() if self.penalty.enabled else None

    @property
    def variant(self) -> str:
        """The Table I configuration these switches select."""
        switches = (self.penalty.enabled, self.curriculum.bidirectional)
        return next(name for name, value in VARIANTS.items() if value == switches)
