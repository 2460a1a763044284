"""TD-MPC2 with bidirectional penalties (§VI.D; docs/method.md, "TD-MPC2").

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

Demos may seed the replay (``seed_demos``): the run's demos (the first ``env.num_demos`` of the
experiment's one demo dataset), converted for the training env and shaped by the same penalty
(RLPD's conversion), join the buffer as forward episodes before the first sample. Off by
default (docs/method.md "TD-MPC2", paragraph "Demo seeding").
"""

from __future__ import annotations

import logging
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
    DIRECTIONS_KEY,
    DISCOUNT_KEY,
    TDMPC2_SETTINGS_KEY,
    TDMPC2TorchRLModule,
)
from bidirpen_ray.config.schema import TDMPC2Settings
from bidirpen_ray.config.specs import learner_spec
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
    """TD-MPC2's RLlib config (Hansen et al. 2024; §VI.D).

    Attributes:
        tdmpc2_settings: ``algorithm.tdmpc2``, whole (:class:`~bidirpen_ray.config.schema.
            TDMPC2Settings`: model sizes, MPPI, loss weights, replay, update ratio); read
            through :attr:`tdmpc2`. The module gets it in its ``model_config``, the learner
            through this config. ``None`` until :func:`~bidirpen_ray.algorithms.tdmpc2.builder.
            tdmpc2_config` sets it; :meth:`validate` refuses ``None``.
        bidirectional: two directions of Q heads (``curriculum.bidirectional``: the curriculum
            samples reverse starts).
        alpha: the forward Q heads' weight in Q_C when bidirectional (``curriculum.alpha``).
        demos: the run's demos, which seed the replay when ``algorithm.tdmpc2.seed_demos``.

    ``bidirectional`` and ``alpha`` are ``None`` until the builder sets them from the
    experiment's curriculum; :meth:`validate` refuses ``None``. RLlib's own ``lr``, ``gamma`` and
    ``train_batch_size_per_learner`` carry ``algorithm.tdmpc2.lr``, ``algorithm.gamma`` (the
    TD targets' and the planner's γ) and ``algorithm.tdmpc2.batch_size``.
    """

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or TDMPC2)
        self.tdmpc2_settings: TDMPC2Settings | None = None
        self.bidirectional: bool | None = None
        self.alpha: float | None = None
        self.demos: DemoSpec | None = None
        # Hansen et al.'s gradient clipping, per optimizer (no experiment sets it).
        self.grad_clip = 20.0
        self.grad_clip_by = "global_norm"
        self.batch_mode = "truncate_episodes"
        # The module emits env actions itself (planned in [−1, 1], mapped to the box).
        self.normalize_actions = False

    @override(AlgorithmConfig)
    def training(
        self,
        *,
        tdmpc2_settings: TDMPC2Settings | Any = NotProvided,
        bidirectional: bool | Any = NotProvided,
        alpha: float | Any = NotProvided,
        demos: DemoSpec | Any | None = NotProvided,
        **kwargs: Any,
    ) -> Any:
        """``AlgorithmConfig.training`` plus ``algorithm.tdmpc2`` (whole), the curriculum's
        switch and α, and the demos."""
        super().training(**kwargs)
        if tdmpc2_settings is not NotProvided:
            self.tdmpc2_settings = tdmpc2_settings
        if bidirectional is not NotProvided:
            self.bidirectional = bidirectional
        if alpha is not NotProvided:
            self.alpha = alpha
        if demos is not NotProvided:
            self.demos = demos
        return self

    @property
    def tdmpc2(self) -> TDMPC2Settings:
        """``algorithm.tdmpc2``; a clear error where the config was not built from an
        experiment."""
        if self.tdmpc2_settings is None:
            raise ValueError(
                "TDMPC2Config has no algorithm.tdmpc2 settings: build it with tdmpc2_config(exp), "
                "or pass training(tdmpc2_settings=...)"
            )
        return self.tdmpc2_settings

    @property
    def num_directions(self) -> int:
        """Directions of Q heads: 2 when bidirectional."""
        return 2 if self.bidirectional else 1

    @property
    def mppi_config(self) -> MPPIConfig:
        return MPPIConfig.of(self.tdmpc2, discount=self.gamma)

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
        return super()._model_config_auto_includes | {
            TDMPC2_SETTINGS_KEY: self.tdmpc2,
            DISCOUNT_KEY: self.gamma,
            DIRECTIONS_KEY: self.num_directions,
            ALPHA_KEY: self.alpha if self.bidirectional else 1.0,
        }

    @override(AlgorithmConfig)
    def validate(self) -> None:
        """RLlib's checks plus what ``algorithm.tdmpc2``'s schema cannot see; every violation is
        a ``ValueError``."""
        super().validate()
        self.tdmpc2  # noqa: B018 -- refuses a config without algorithm.tdmpc2
        if self.bidirectional is None or self.alpha is None:
            raise ValueError(
                "TDMPC2Config needs the curriculum's bidirectional switch and alpha: build it "
                "with tdmpc2_config(exp), or pass training(bidirectional=..., alpha=...)"
            )
        if self.tdmpc2.seed_demos and self.demos is None:
            raise ValueError("TD-MPC2's seed_demos needs a demo dataset (DemoSpec)")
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
        settings = self.config.tdmpc2
        self.buffer = SubTrajectoryBuffer(settings.horizon, settings.buffer_capacity)
        self.rng = np.random.default_rng(self.config.seed)
        self.updates = 0
        self.planning = False
        if settings.seed_demos:
            self._seed_with_demos(obs_space, action_space)

    def _seed_with_demos(self, obs_space: gym.Space[Any], action_space: gym.Space[Any]) -> None:
        from bidirpen_ray.algorithms.demo_episodes import demo_episodes_for
        from bidirpen_ray.demos.cache import load_run_demos

        spec = self.config.demos
        assert spec is not None  # validate() refuses seed_demos without demos
        penalty = learner_spec(self.config.learner_config_dict).penalty
        demos = load_run_demos(spec)
        episodes = demo_episodes_for(
            demos,
            len(demos.trajectories),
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
            direction=int(reverse and self.config.num_directions == 2),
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
        settings = self.config.tdmpc2
        episodes = sample_env_steps(self, settings.rollout_steps_per_iteration)
        new_steps = 0
        for episode in episodes:
            self._add(episode)
            new_steps += len(episode)
        # RLlib's own lifetime count (checkpointed with the algorithm's metrics).
        env_steps = self.metrics.peek(
            (ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0
        )
        updates = 0
        if env_steps >= settings.seed_steps and self.buffer.num_windows() > 0:
            if not self.planning:
                updates = max(1, round(settings.seed_steps * settings.utd_ratio))
                self._start_planning()
            else:
                updates = max(1, round(new_steps * settings.utd_ratio))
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
