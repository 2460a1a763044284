"""TD-MPC2 with bidirectional penalties (§VI.D; DESIGN.md "Diffusion Policy and TD-MPC2").

Hansen et al.'s TD-MPC2 learns an implicit world model (encoder, latent dynamics, reward head, Q
ensemble, policy prior) and acts by MPPI planning in its latent space. One training step
(:meth:`TDMPC2.training_step`):

1. Sample ``rollout_steps_per_iteration`` env steps (the EnvRunners plan with the module:
   uniform actions until ``seed_steps``, then MPPI) and add the pieces to the
   :class:`~bidirpen_ray.algorithms.tdmpc2.subtrajectory_buffer.SubTrajectoryBuffer`.
   The stored reward is the episode's, which the env's penalty wrapper already shaped
   (r' = r − ρ · p_t with the experiment's penalty: the §VI.D threshold deviation and the
   unsafe-action term when ``penalty.threshold`` / ``unused_mode: off_reference`` are set),
   so the reward head, the value targets and planning all see r'. Reverse-start episodes come
   from the curriculum (bidirectional on); each episode's direction is kept for the Q heads.
2. Once ``seed_steps`` env steps are in: ``utd_ratio`` gradient updates per new env step
   (``seed_steps · utd_ratio`` at once the first time, Hansen et al.'s pre-training), each on
   ``train_batch_size_per_learner`` sub-trajectories of ``horizon`` steps.
3. Sync the weights (and the ``planning`` switch) to the EnvRunners.

Demos may seed the replay (``seed_demos`` > 0): the first demos of the experiment's one demo
dataset, converted for the training env and shaped by the same penalty (RLPD's conversion),
join the buffer as forward episodes before the first sample. Off by default (README "Method").
"""

from __future__ import annotations

import logging
from dataclasses import asdict
from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.env import INPUT_ENV_SINGLE_SPACES
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    LEARNER_RESULTS,
    LEARNER_UPDATE_TIMER,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    TIMERS,
)

from bidirpen_ray import info_keys
from bidirpen_ray.algorithms.sampling import sample_env_steps, sync_inference_weights
from bidirpen_ray.algorithms.tdmpc2.planner import MPPIConfig
from bidirpen_ray.algorithms.tdmpc2.subtrajectory_buffer import SubTrajectoryBuffer
from bidirpen_ray.algorithms.tdmpc2.torch.tdmpc2_torch_learner import (
    ACTIONS,
    DIRECTION,
    OBS,
    REWARDS,
    TERMINATED,
)
from bidirpen_ray.algorithms.tdmpc2.torch.tdmpc2_torch_rl_module import (
    ALPHA_KEY,
    MPPI_KEY,
    SIZES_KEY,
    TDMPC2TorchRLModule,
)
from bidirpen_ray.algorithms.tdmpc2.world_model import WorldModelSizes
from bidirpen_ray.config.learner import learner_spec
from bidirpen_ray.specs import DemoSpec

logger = logging.getLogger(__name__)

#: Metrics of the replay (logged every iteration, as ``learners/<name>``).
BUFFER_STEPS = "tdmpc2_buffer_env_steps"
UPDATES = "tdmpc2_updates"
PLANNING = "tdmpc2_planning"

#: Algorithm state keys (checkpoints carry the replay, so a resumed trial goes on learning).
_BUFFER_STATE = "tdmpc2_buffer"
_COUNTERS_STATE = "tdmpc2_counters"


class TDMPC2Config(AlgorithmConfig):
    """TD-MPC2's settings (Hansen et al. 2024; sizes for 2 CPU cores, README "Method").

    Attributes:
        model_sizes: :class:`~bidirpen_ray.algorithms.tdmpc2.world_model.WorldModelSizes`
            fields other than the spaces' dims (``num_directions`` is set from the curriculum).
        mppi: :class:`~bidirpen_ray.algorithms.tdmpc2.planner.MPPIConfig` fields (its
            ``discount`` is ``gamma``).
        consistency_coef / reward_coef / value_coef / entropy_coef: the loss weights.
        rho: ρ of the loss's decay over the horizon (Hansen et al.: 0.5; not the penalty's ρ).
        enc_lr_scale: the encoder's learning-rate factor.
        tau: the target Q heads' EMA rate (and the Q scale's).
        utd_ratio: gradient updates per env step.
        seed_steps: env steps of uniform actions before planning and learning start.
        buffer_capacity: env steps kept in the replay.
        rollout_steps_per_iteration: env steps sampled per ``train()`` call (over all runners).
        alpha: the forward Q heads' weight in Q_C when bidirectional.
        bidirectional: two directions of Q heads (the curriculum samples reverse starts).
        demos / seed_demos: the demo dataset and how many of its demos seed the replay.
    """

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or TDMPC2)
        self.model_sizes: dict[str, Any] = {}
        self.mppi: dict[str, Any] = {}
        self.consistency_coef = 20.0
        self.reward_coef = 0.1
        self.value_coef = 0.1
        self.entropy_coef = 1e-4
        self.rho = 0.5
        self.enc_lr_scale = 0.3
        self.tau = 0.01
        self.utd_ratio = 1.0
        self.seed_steps = 1000
        self.buffer_capacity = 1_000_000
        self.rollout_steps_per_iteration = 200
        self.alpha = 0.5
        self.bidirectional = False
        self.demos: DemoSpec | None = None
        self.seed_demos = 0
        self.lr = 3e-4
        self.gamma = 0.99
        self.grad_clip = 20.0
        self.grad_clip_by = "global_norm"
        self.train_batch_size_per_learner = 256
        self.batch_mode = "truncate_episodes"
        # The module emits env actions itself (planned in [−1, 1], mapped to the box).
        self.normalize_actions = False

    @override(AlgorithmConfig)
    def training(
        self,
        *,
        model_sizes: dict[str, Any] | Any = NotProvided,
        mppi: dict[str, Any] | Any = NotProvided,
        consistency_coef: float | Any = NotProvided,
        reward_coef: float | Any = NotProvided,
        value_coef: float | Any = NotProvided,
        entropy_coef: float | Any = NotProvided,
        rho: float | Any = NotProvided,
        enc_lr_scale: float | Any = NotProvided,
        tau: float | Any = NotProvided,
        utd_ratio: float | Any = NotProvided,
        seed_steps: int | Any = NotProvided,
        buffer_capacity: int | Any = NotProvided,
        rollout_steps_per_iteration: int | Any = NotProvided,
        alpha: float | Any = NotProvided,
        bidirectional: bool | Any = NotProvided,
        demos: DemoSpec | Any | None = NotProvided,
        seed_demos: int | Any = NotProvided,
        **kwargs: Any,
    ) -> Any:
        """``AlgorithmConfig.training`` plus TD-MPC2's settings (class attributes)."""
        super().training(**kwargs)
        settings = {
            "model_sizes": model_sizes,
            "mppi": mppi,
            "consistency_coef": consistency_coef,
            "reward_coef": reward_coef,
            "value_coef": value_coef,
            "entropy_coef": entropy_coef,
            "rho": rho,
            "enc_lr_scale": enc_lr_scale,
            "tau": tau,
            "utd_ratio": utd_ratio,
            "seed_steps": seed_steps,
            "buffer_capacity": buffer_capacity,
            "rollout_steps_per_iteration": rollout_steps_per_iteration,
            "alpha": alpha,
            "bidirectional": bidirectional,
            "demos": demos,
            "seed_demos": seed_demos,
        }
        for name, value in settings.items():
            if value is not NotProvided:
                setattr(self, name, value)
        return self

    @property
    def mppi_config(self) -> MPPIConfig:
        return MPPIConfig(**{**self.mppi, "discount": self.gamma})

    @override(AlgorithmConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        return RLModuleSpec(module_class=TDMPC2TorchRLModule)

    @override(AlgorithmConfig)
    def get_default_learner_class(self) -> Any:
        if self.framework_str != "torch":
            raise ValueError(f"TD-MPC2 supports framework 'torch' only, got {self.framework_str!r}")
        from bidirpen_ray.algorithms.tdmpc2.torch.tdmpc2_torch_learner import (
            TDMPC2TorchLearner,
        )

        return TDMPC2TorchLearner

    @property
    @override(AlgorithmConfig)
    def _model_config_auto_includes(self) -> dict[str, Any]:
        sizes = {**self.model_sizes, "num_directions": 2 if self.bidirectional else 1}
        return super()._model_config_auto_includes | {
            SIZES_KEY: sizes,
            MPPI_KEY: asdict(self.mppi_config),
            ALPHA_KEY: self.alpha if self.bidirectional else 1.0,
        }

    @override(AlgorithmConfig)
    def validate(self) -> None:
        """RLlib's checks plus TD-MPC2's; every violation is a ``ValueError``."""
        super().validate()
        self.mppi_config  # noqa: B018 -- MPPIConfig checks horizon, samples, elites
        WorldModelSizes(obs_dim=1, action_dim=1, **self.model_sizes)  # checks the sizes
        if self.utd_ratio <= 0:
            raise ValueError(f"TD-MPC2's utd_ratio must be > 0, got {self.utd_ratio}")
        if self.seed_steps < self.mppi_config.horizon:
            raise ValueError(
                f"TD-MPC2's seed_steps ({self.seed_steps}) must be >= the planning horizon "
                f"({self.mppi_config.horizon}): the first update needs one window"
            )
        if self.seed_demos > 0 and self.demos is None:
            raise ValueError("TD-MPC2's seed_demos > 0 needs a demo dataset (DemoSpec)")
        if self.action_space is not None and not isinstance(self.action_space, gym.spaces.Box):
            raise ValueError(
                "TD-MPC2 needs a continuous (Box) action space, got "
                f"{type(self.action_space).__name__}"
            )


def to_unit_box(actions: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    """The env's action box → [−1, 1] (the world model's action units)."""
    low = np.asarray(space.low, dtype=np.float32).reshape(-1)
    high = np.asarray(space.high, dtype=np.float32).reshape(-1)
    span = np.maximum(high - low, 1e-8)
    return np.clip(2 * (actions.reshape(len(actions), -1) - low) / span - 1, -1, 1)


class TDMPC2(Algorithm):
    """TD-MPC2 with bidirectional penalties; see the module docstring."""

    config: TDMPC2Config

    @classmethod
    @override(Algorithm)
    def get_default_config(cls) -> AlgorithmConfig:
        return TDMPC2Config()

    @override(Algorithm)
    def setup(self, config: AlgorithmConfig) -> None:
        super().setup(config)
        obs_space, action_space = self.env_runner_group.get_spaces()[INPUT_ENV_SINGLE_SPACES]
        self.action_space = action_space
        self.buffer = SubTrajectoryBuffer(
            self.config.mppi_config.horizon, self.config.buffer_capacity
        )
        self.rng = np.random.default_rng(self.config.seed)
        self.updates = 0
        self.planning = False
        if self.config.seed_demos > 0:
            self._seed_with_demos(obs_space, action_space)

    def _seed_with_demos(self, obs_space: gym.Space[Any], action_space: gym.Space[Any]) -> None:
        from bidirpen_ray.algorithms.bidir_rlpd.demo_episodes import demo_episodes_for
        from bidirpen_ray.demos.maniskill_format import load_demos

        spec = self.config.demos
        assert spec is not None  # validate() refuses seed_demos without demos
        penalty = learner_spec(self.config.learner_config_dict).penalty
        episodes = demo_episodes_for(
            load_demos(spec.path, env_id=spec.env_id),
            self.config.seed_demos,
            penalty,
            obs_space,
            action_space,
            self.config.env_config,
        )
        for episode in episodes:
            self._add(episode, demo=True)
        logger.info(
            "TD-MPC2: %d demos of %s seed the replay (%d env steps)",
            len(episodes),
            spec.path,
            len(self.buffer),
        )

    def _add(self, episode: SingleAgentEpisode, demo: bool = False) -> None:
        infos = list(episode.get_infos())
        reverse = bool(infos and infos[0].get(info_keys.IS_REVERSE, False))
        actions = np.asarray(episode.get_actions(), dtype=np.float32)
        if len(actions) == 0:
            return
        self.buffer.add(
            f"demo-{episode.id_}" if demo else episode.id_,
            np.asarray(episode.get_observations(), dtype=np.float32).reshape(len(actions) + 1, -1),
            to_unit_box(actions, self.action_space),
            np.asarray(episode.get_rewards(), dtype=np.float32),
            done=episode.is_done,
            terminated=episode.is_terminated,
            direction=int(reverse and self.config.bidirectional),
        )

    def _sync_weights(self) -> None:
        sync_inference_weights(self)

    def _start_planning(self) -> None:
        self.learner_group.foreach_learner(
            lambda learner: learner.module[DEFAULT_MODULE_ID].unwrapped().planning.fill_(1.0)
        )
        self.planning = True

    def _update_batch(self) -> MultiAgentBatch:
        windows = self.buffer.sample(self.config.train_batch_size_per_learner, self.rng)
        batch = SampleBatch(
            {
                OBS: windows.obs,
                ACTIONS: windows.actions,
                REWARDS: windows.rewards,
                TERMINATED: windows.terminated,
                DIRECTION: windows.direction,
            }
        )
        return MultiAgentBatch({DEFAULT_MODULE_ID: batch}, env_steps=len(windows.direction))

    @override(Algorithm)
    def training_step(self) -> None:
        if not self.config.enable_env_runner_and_connector_v2:
            raise ValueError("TD-MPC2 runs on RLlib's new API stack only")
        episodes = sample_env_steps(self, self.config.rollout_steps_per_iteration)
        new_steps = 0
        for episode in episodes:
            self._add(episode)
            new_steps += len(episode)
        # RLlib's own lifetime count (checkpointed with the algorithm's metrics).
        env_steps = self.metrics.peek(
            (ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0
        )
        updates = 0
        if env_steps >= self.config.seed_steps and self.buffer.num_windows() > 0:
            if not self.planning:
                updates = max(1, round(self.config.seed_steps * self.config.utd_ratio))
                self._start_planning()
            else:
                updates = max(1, round(new_steps * self.config.utd_ratio))
        timesteps = {NUM_ENV_STEPS_SAMPLED_LIFETIME: env_steps}
        with self.metrics.log_time((TIMERS, LEARNER_UPDATE_TIMER)):
            for _ in range(updates):
                learner_results = self.learner_group.update(
                    batch=self._update_batch(), timesteps=timesteps
                )
                self.metrics.aggregate(learner_results, key=LEARNER_RESULTS)
        self.updates += updates
        # Under the learners' results (what the project's reports and MLflow keep).
        self.metrics.log_value((LEARNER_RESULTS, BUFFER_STEPS), len(self.buffer), window=1)
        self.metrics.log_value((LEARNER_RESULTS, UPDATES), self.updates, window=1)
        self.metrics.log_value((LEARNER_RESULTS, PLANNING), float(self.planning), window=1)
        self._sync_weights()

    @override(Algorithm)
    def get_state(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        """RLlib's state plus the replay and the counters (a restored run goes on learning)."""
        state = super().get_state(*args, **kwargs)
        state[_BUFFER_STATE] = self.buffer.get_state()
        state[_COUNTERS_STATE] = {
            "updates": self.updates,
            "planning": self.planning,
            "rng": self.rng.bit_generator.state,
        }
        return state

    @override(Algorithm)
    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        if _BUFFER_STATE in state:
            self.buffer.set_state(state[_BUFFER_STATE])
        counters = state.get(_COUNTERS_STATE)
        if counters:
            self.updates = int(counters["updates"])
            self.planning = bool(counters["planning"])
            self.rng.bit_generator.state = counters["rng"]
