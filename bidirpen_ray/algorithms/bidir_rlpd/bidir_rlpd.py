"""RLPD with bidirectional penalties (§VI.B; Ball et al. 2023 "Efficient Online RL with Offline
Data"): SAC plus symmetric demo/online sampling, a LayerNorm critic ensemble and a high UTD ratio.

One training step, top to bottom (:meth:`BidirRLPD.training_step`):

1. Sample ``rollout_fragment_length × num_envs`` env steps with the current policy and store
   them in the online replay buffer (rewards already shaped r' = r − ρ·p by the env wrapper;
   reverse starts from the env when bidirectional is on).
2. ``utd_ratio`` times: draw a batch of ``round(demo_fraction · B)`` demonstration transitions
   and ``B − round(demo_fraction · B)`` online ones (symmetric sampling: 50 % by default), and
   take one critic step on it (ensemble of ``critic_ensemble_size`` LayerNorm Q-nets, target =
   min over a random subset of ``critic_subset_size`` target nets, Polyak-averaged targets).
   Only the last of these steps also updates the actor (on the ensemble-mean Q, with §VI.E's
   policy penalty) and the temperature α.
3. Sync the actor's weights to the EnvRunners.

The demonstrations are the experiment's demo dataset (``demos``, a
:class:`~bidirpen_ray.specs.DemoSpec`: the grid maze's BFS paths in ManiSkill's trajectory
format, prepared on the driver before the algorithm is built; README "Method"), shaped by the
same penalty path as the online episodes and kept in a second uniform replay buffer. UTD per env
step is ``utd_ratio / (rollout_fragment_length × num_envs × max(num_env_runners, 1))``.
"""

from __future__ import annotations

import logging
from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.algorithms.dqn.dqn import calculate_rr_weights
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.env import INPUT_ENV_SINGLE_SPACES
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.execution.rollout_ops import synchronous_parallel_sample
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import (
    ALL_MODULES,
    ENV_RUNNER_RESULTS,
    ENV_RUNNER_SAMPLING_TIMER,
    LEARNER_RESULTS,
    LEARNER_UPDATE_TIMER,
    NUM_AGENT_STEPS_SAMPLED_LIFETIME,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    REPLAY_BUFFER_ADD_DATA_TIMER,
    REPLAY_BUFFER_SAMPLE_TIMER,
    SYNCH_WORKER_WEIGHTS_TIMER,
    TIMERS,
)

from bidirpen_ray.algorithms.bidir_rlpd.torch.bidir_rlpd_torch_learner import UPDATE_ACTOR_KEY
from bidirpen_ray.algorithms.bidir_rlpd.torch.bidir_rlpd_torch_rl_module import (
    ENSEMBLE_SIZE_KEY,
    LAYER_NORM_KEY,
    BidirRLPDTorchRLModule,
)
from bidirpen_ray.algorithms.bidir_sac.bidir_sac import BidirSAC, BidirSACConfig
from bidirpen_ray.algorithms.bidir_sac.transition_replay_buffer import TransitionReplayBuffer
from bidirpen_ray.config.learner import learner_spec
from bidirpen_ray.demos.maniskill_format import load_demos
from bidirpen_ray.envs.registry import get_entry
from bidirpen_ray.specs import DemoSpec

logger = logging.getLogger(__name__)

#: Env families whose demo datasets RLPD can replay (discrete actions, BFS demos).
DEMO_ENV_FAMILIES: frozenset[str] = frozenset({"grid_maze"})


class BidirRLPDConfig(BidirSACConfig):
    """``BidirSACConfig`` plus RLPD's settings (Ball et al. 2023; defaults from its paper).

    Attributes:
        critic_ensemble_size: E, number of Q-networks (RLPD: 10).
        critic_subset_size: M, target = min over a random M-subset of the target nets (RLPD: 2).
        critic_layer_norm: LayerNorm after every hidden layer of each Q-net (RLPD: on).
        demo_fraction: Share of each train batch drawn from the demonstrations (RLPD: 0.5).
        demos: The demo dataset (:class:`~bidirpen_ray.specs.DemoSpec`); None is allowed only
            with ``demo_fraction = 0``.
        num_demos: The first ``num_demos`` demos of it fill the offline buffer.
        utd_ratio: Critic updates per training step (the actor updates once per step).
    """

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or BidirRLPD)
        self.critic_ensemble_size = 10
        self.critic_subset_size = 2
        self.critic_layer_norm = True
        self.demo_fraction = 0.5
        self.demos: DemoSpec | None = None
        self.num_demos = 20
        self.utd_ratio = 10
        # RLPD's ensemble replaces SAC's twin Q.
        self.twin_q = False

    @override(BidirSACConfig)
    def training(
        self,
        *,
        critic_ensemble_size: int | Any = NotProvided,
        critic_subset_size: int | Any = NotProvided,
        critic_layer_norm: bool | Any = NotProvided,
        demo_fraction: float | Any = NotProvided,
        demos: DemoSpec | Any | None = NotProvided,
        num_demos: int | Any = NotProvided,
        utd_ratio: int | Any = NotProvided,
        **kwargs: Any,
    ) -> Any:
        """BidirSAC's ``training()`` plus RLPD's settings (see the class attributes)."""
        super().training(**kwargs)
        settings = {
            "critic_ensemble_size": critic_ensemble_size,
            "critic_subset_size": critic_subset_size,
            "critic_layer_norm": critic_layer_norm,
            "demo_fraction": demo_fraction,
            "demos": demos,
            "num_demos": num_demos,
            "utd_ratio": utd_ratio,
        }
        for name, value in settings.items():
            if value is not NotProvided:
                setattr(self, name, value)
        return self

    @override(BidirSACConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        return RLModuleSpec(module_class=BidirRLPDTorchRLModule)

    @override(BidirSACConfig)
    def get_default_learner_class(self) -> Any:
        if self.framework_str != "torch":
            raise ValueError(
                f"BidirRLPD supports framework 'torch' only, got {self.framework_str!r}"
            )
        from bidirpen_ray.algorithms.bidir_rlpd.torch.bidir_rlpd_torch_learner import (
            BidirRLPDTorchLearner,
        )

        return BidirRLPDTorchLearner

    @property
    @override(BidirSACConfig)
    def _model_config_auto_includes(self) -> dict[str, Any]:
        return super()._model_config_auto_includes | {
            ENSEMBLE_SIZE_KEY: self.critic_ensemble_size,
            LAYER_NORM_KEY: self.critic_layer_norm,
        }

    @override(BidirSACConfig)
    def validate(self) -> None:
        """BidirSAC's checks plus RLPD's; every violation is a ``ValueError``."""
        super().validate()
        if self.critic_ensemble_size < 2:
            raise ValueError(f"critic_ensemble_size must be >= 2, got {self.critic_ensemble_size}")
        if not 1 <= self.critic_subset_size <= self.critic_ensemble_size:
            raise ValueError(
                f"critic_subset_size must lie in [1, critic_ensemble_size = "
                f"{self.critic_ensemble_size}], got {self.critic_subset_size}"
            )
        if not 0.0 <= self.demo_fraction <= 1.0:
            raise ValueError(f"demo_fraction must lie in [0, 1], got {self.demo_fraction}")
        if self.num_demos < 1:
            raise ValueError(f"num_demos must be >= 1, got {self.num_demos}")
        if self.utd_ratio < 1:
            raise ValueError(f"utd_ratio must be >= 1, got {self.utd_ratio}")
        if self.twin_q:
            raise ValueError("BidirRLPD uses its critic ensemble; twin_q must be False")
        if self.action_space is not None and type(self.action_space).__name__ != "Discrete":
            raise ValueError(
                "BidirRLPD supports Discrete action spaces only (its demos are the grid maze's); "
                f"got {type(self.action_space).__name__}; on continuous-action tasks use sac, "
                "ppo or ppo_kl"
            )
        env_name = (self.env_config or {}).get("name")
        if env_name is not None:
            family = get_entry(str(env_name)).family
            if family not in DEMO_ENV_FAMILIES:
                raise ValueError(
                    f"BidirRLPD's demonstrations are of env families "
                    f"{sorted(DEMO_ENV_FAMILIES)} only; env {env_name!r} is {family!r} "
                    "(continuous-action ManiSkill tasks: use sac, ppo or ppo_kl)"
                )
        if self.demo_fraction > 0 and self.demos is None:
            raise ValueError(
                "demo_fraction > 0 needs demos (the DemoSpec of the experiment's demo file)"
            )


class BidirRLPD(BidirSAC):
    """RLPD with bidirectional penalties; see the module docstring and :class:`BidirRLPDConfig`."""

    config: BidirRLPDConfig
    demo_buffer: TransitionReplayBuffer | None

    @classmethod
    @override(BidirSAC)
    def get_default_config(cls) -> AlgorithmConfig:
        return BidirRLPDConfig()

    @override(BidirSAC)
    def setup(self, config: AlgorithmConfig) -> None:
        super().setup(config)
        self.demo_buffer = None
        if self.config.demo_fraction > 0 and self.config.demos is not None:
            from bidirpen_ray.algorithms.bidir_rlpd.demo_episodes import demo_replay_buffer

            spec = self.config.demos
            obs_space, action_space = self.env_runner_group.get_spaces()[INPUT_ENV_SINGLE_SPACES]
            self.demo_buffer = demo_replay_buffer(
                load_demos(spec.path, env_id=spec.env_id),
                self.config.num_demos,
                learner_spec(self.config.learner_config_dict).penalty,
                obs_space,
                action_space,
            )
            logger.info(
                "RLPD: %d demos of %s, %d transitions in the offline buffer",
                self.config.num_demos,
                spec.path,
                self.demo_buffer.get_num_timesteps(),
            )

    def demo_batch_size(self) -> int:
        """Demonstration transitions per train batch: round(demo_fraction · B)."""
        if self.demo_buffer is None:
            return 0
        return round(self.config.demo_fraction * self.config.total_train_batch_size)

    def sample_symmetric_batch(self) -> list[SingleAgentEpisode]:
        """One train batch: demo and online one-transition episodes (RLPD's symmetric sampling)."""
        n_demo = self.demo_batch_size()
        n_online = self.config.total_train_batch_size - n_demo
        kwargs: dict[str, Any] = {
            "n_step": self.config.n_step,
            "gamma": self.config.gamma,
            "sample_episodes": True,
            "batch_length_T": 0,
            "lookback": 0,
        }
        episodes: list[SingleAgentEpisode] = []
        if n_online > 0:
            episodes += self.local_replay_buffer.sample(num_items=n_online, **kwargs)
        if n_demo > 0 and self.demo_buffer is not None:
            episodes += self.demo_buffer.sample(num_items=n_demo, **kwargs)
        return episodes

    @override(BidirSAC)
    def training_step(self) -> None:
        if not self.config.enable_env_runner_and_connector_v2:
            raise ValueError("BidirRLPD runs on RLlib's new API stack only")
        store_weight, train_weight = calculate_rr_weights(self.config)
        for _ in range(store_weight):
            with self.metrics.log_time((TIMERS, ENV_RUNNER_SAMPLING_TIMER)):
                episodes, env_runner_results = synchronous_parallel_sample(
                    worker_set=self.env_runner_group,
                    concat=True,
                    sample_timeout_s=self.config.sample_timeout_s,
                    _uses_new_env_runners=True,
                    _return_metrics=True,
                )
            self.metrics.aggregate(env_runner_results, key=ENV_RUNNER_RESULTS)
            with self.metrics.log_time((TIMERS, REPLAY_BUFFER_ADD_DATA_TIMER)):
                self.local_replay_buffer.add(episodes)

        env_steps = self.metrics.peek(
            (ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0
        )
        if env_steps < self.config.num_steps_sampled_before_learning_starts:
            return
        timesteps = {
            NUM_ENV_STEPS_SAMPLED_LIFETIME: env_steps,
            NUM_AGENT_STEPS_SAMPLED_LIFETIME: self.metrics.peek(
                (ENV_RUNNER_RESULTS, NUM_AGENT_STEPS_SAMPLED_LIFETIME), default={}
            ),
        }
        learner_results: list[Any] = []
        for _ in range(train_weight):
            for update in range(self.config.utd_ratio):
                with self.metrics.log_time((TIMERS, REPLAY_BUFFER_SAMPLE_TIMER)):
                    batch = self.sample_symmetric_batch()
                with self.metrics.log_time((TIMERS, LEARNER_UPDATE_TIMER)):
                    learner_results = self.learner_group.update(
                        episodes=batch,
                        timesteps={
                            **timesteps,
                            UPDATE_ACTOR_KEY: update == self.config.utd_ratio - 1,
                        },
                    )
                self.metrics.aggregate(learner_results, key=LEARNER_RESULTS)

        with self.metrics.log_time((TIMERS, SYNCH_WORKER_WEIGHTS_TIMER)):
            self.env_runner_group.sync_weights(
                from_worker_or_learner_group=self.learner_group,
                policies=set(learner_results[0].keys()) - {ALL_MODULES},
                global_vars=None,
                inference_only=True,
            )
