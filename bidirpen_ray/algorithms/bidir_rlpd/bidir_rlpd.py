"""RLPD with bidirectional penalties (§VI.B; Ball et al. 2023 "Efficient Online RL with Offline
Data"): SAC plus symmetric demo/online sampling, a LayerNorm critic ensemble and a high UTD ratio,
on discrete (grid maze) and continuous (ManiSkill) actions -- the RFCL recipe's learner.

One training step, top to bottom (:meth:`BidirRLPD.training_step`):

1. Sample ``rollout_fragment_length × num_envs`` env steps with the current policy and append
   their transitions to the online table (rewards already shaped r' = r − ρ·p by the env wrapper;
   reverse starts from the curriculum wrapper when bidirectional is on).
2. Owe ``utd_ratio`` gradient steps per sampled env step (fractional ratios carry over: 0.5 is
   one step every two env steps) and take the ``n`` steps due in one ``LearnerGroup.update`` call:
   ``n`` batches of B transitions back to back, each exactly ``round(demo_fraction · B)``
   demonstration rows and the rest online rows (symmetric sampling), one critic step per batch
   (ensemble of ``critic_ensemble_size`` LayerNorm Q-nets, target = min over a random subset of
   ``critic_subset_size`` target nets, Polyak-averaged targets after every step); every
   ``actor_update_every``-th step also updates the actor (with §VI.E's policy penalty) and α.
3. Sync the actor's weights to the EnvRunners.

The demonstrations are the experiment's demo dataset (``demos``, a
:class:`~bidirpen_ray.specs.DemoSpec`: the grid maze's BFS paths or ManiSkill's motion-planning
demos in the training controller, prepared on the driver before the algorithm is built;
docs/method.md "RLPD", paragraph "Demos"), rewards relabelled with the task's sparse reward and
shaped by the same penalty path as the online episodes, in a second table. Both tables are numpy
columns (:mod:`~bidirpen_ray.algorithms.bidir_rlpd.transition_table`): a batch goes to the learner
without RLlib's per-transition episode objects and connector pipeline.
"""

from __future__ import annotations

import logging
from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.env import INPUT_ENV_SINGLE_SPACES
from ray.rllib.execution.rollout_ops import synchronous_parallel_sample
from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch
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

from bidirpen_ray.algorithms.bidir_rlpd.torch.bidir_rlpd_torch_rl_module import (
    RLPD_SETTINGS_KEY,
    BidirRLPDTorchRLModule,
)
from bidirpen_ray.algorithms.bidir_rlpd.transition_table import (
    TransitionTable,
    transition_columns,
)
from bidirpen_ray.algorithms.bidir_sac.bidir_sac import BidirSAC, BidirSACConfig
from bidirpen_ray.algorithms.bidir_sac.policy_penalty import policy_penalty_is_active
from bidirpen_ray.config.schema import RLPDConfig
from bidirpen_ray.config.specs import learner_spec
from bidirpen_ray.curriculum.callback import CurriculumCallback, curriculum_callback
from bidirpen_ray.demos.cache import load_run_demos
from bidirpen_ray.specs import DemoSpec

logger = logging.getLogger(__name__)


class BidirRLPDConfig(BidirSACConfig):
    """``BidirSACConfig`` plus RLPD's settings (Ball et al. 2023; RFCL's ManiSkill configs).

    Attributes:
        rlpd_settings: The experiment's ``algorithm.rlpd``
            (:class:`~bidirpen_ray.config.schema.RLPDConfig`, every default and range there),
            read through :attr:`rlpd`; the RL module gets it through ``model_config``
            (:func:`~bidirpen_ray.algorithms.bidir_rlpd.torch.bidir_rlpd_torch_rl_module.
            rlpd_settings_from`) and the learner through this config.
        demos: The demo dataset of the offline half (:class:`~bidirpen_ray.specs.DemoSpec`);
            None is allowed only with ``demo_fraction = 0``.
    """

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or BidirRLPD)
        self.rlpd_settings: RLPDConfig | None = None
        self.demos: DemoSpec | None = None
        # RLPD's ensemble replaces SAC's twin Q.
        self.twin_q = False

    @override(BidirSACConfig)
    def training(
        self,
        *,
        rlpd_settings: RLPDConfig | Any = NotProvided,
        demos: DemoSpec | Any | None = NotProvided,
        **kwargs: Any,
    ) -> Any:
        """BidirSAC's ``training()`` plus ``rlpd_settings`` and ``demos``."""
        super().training(**kwargs)
        if rlpd_settings is not NotProvided:
            self.rlpd_settings = rlpd_settings
        if demos is not NotProvided:
            self.demos = demos
        return self

    @property
    def rlpd(self) -> RLPDConfig:
        """The experiment's ``algorithm.rlpd``.

        Raises:
            ValueError: ``rlpd_settings`` was not given.
        """
        if not isinstance(self.rlpd_settings, RLPDConfig):
            raise ValueError(
                f"{type(self).__name__}.rlpd_settings must be the experiment's algorithm.rlpd "
                f"(an RLPDConfig), got {type(self.rlpd_settings).__name__}; build the config "
                "with bidirpen_ray.runtime.bridge.build_algorithm_config"
            )
        return self.rlpd_settings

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
        return super()._model_config_auto_includes | {RLPD_SETTINGS_KEY: self.rlpd_settings}

    @override(BidirSACConfig)
    def validate(self) -> None:
        """BidirSAC's checks plus what the schema cannot see (RLlib's ``twin_q``, the spaces,
        the demo dataset); every violation is a ``ValueError``. Ranges are the schema's."""
        super().validate()
        rlpd = self.rlpd
        if self.twin_q:
            raise ValueError("BidirRLPD uses its critic ensemble; twin_q must be False")
        if self.action_space is not None and not isinstance(
            self.action_space, gym.spaces.Discrete | gym.spaces.Box
        ):
            raise ValueError(
                "BidirRLPD supports Discrete or Box action spaces, got "
                f"{type(self.action_space).__name__}"
            )
        if rlpd.demo_fraction > 0 and self.demos is None:
            raise ValueError(
                "demo_fraction > 0 needs demos (the DemoSpec of the experiment's demo file)"
            )


class BidirRLPD(BidirSAC):
    """RLPD with bidirectional penalties; see the module docstring and :class:`BidirRLPDConfig`."""

    config: BidirRLPDConfig
    online_table: TransitionTable
    demo_table: TransitionTable | None

    @classmethod
    @override(BidirSAC)
    def get_default_config(cls) -> AlgorithmConfig:
        return BidirRLPDConfig()

    @override(BidirSAC)
    def _create_local_replay_buffer_if_necessary(self, config: Any) -> None:
        # RLPD replays from its own transition tables (setup), not from an episode buffer.
        return None

    @override(BidirSAC)
    def setup(self, config: AlgorithmConfig) -> None:
        super().setup(config)
        obs_space, action_space = self.env_runner_group.get_spaces()[INPUT_ENV_SINGLE_SPACES]
        self.policy_columns = policy_term_columns(
            action_space,
            learner_spec(self.config.learner_config_dict).penalty,
            self.config.sac.policy_penalty,
        )
        rlpd = self.config.rlpd
        self.online_table = TransitionTable(self.config.sac.replay_capacity, seed=self.config.seed)
        self.demo_table = None
        self._update_credit = 0.0
        self._stage_two = False
        if rlpd.demo_fraction > 0 and self.config.demos is not None:
            from bidirpen_ray.algorithms.demo_episodes import demo_episodes_for

            spec = self.config.demos
            demos = load_run_demos(spec)
            episodes = demo_episodes_for(
                demos,
                len(demos.trajectories),
                learner_spec(self.config.learner_config_dict).penalty,
                obs_space,
                action_space,
                self.config.env_config,
            )
            columns = transition_columns(episodes, **self.policy_columns)
            seed = None if self.config.seed is None else self.config.seed + 1
            self.demo_table = TransitionTable(len(columns[Columns.REWARDS]), seed=seed)
            self.demo_table.add(columns)
            logger.info(
                "RLPD: %d demos of %s, %d transitions in the offline table",
                len(demos.trajectories),
                spec.path,
                len(self.demo_table),
            )

    @override(BidirSAC)
    def replay_state(self) -> dict[str, Any]:
        """Both transition tables, the stage and the UTD credit (see :meth:`BidirSAC.get_state`):
        a resumed run samples the same online and offline rows -- after RFCL's stage switch,
        the stage-1 replay among the offline ones."""
        return {
            "online": self.online_table.get_state(),
            "demo": None if self.demo_table is None else self.demo_table.get_state(),
            "stage_two": self._stage_two,
            "update_credit": self._update_credit,
        }

    @override(BidirSAC)
    def load_replay_state(self, replay: dict[str, Any]) -> None:
        self.online_table = TransitionTable.from_state(replay["online"])
        if replay["demo"] is not None:
            self.demo_table = TransitionTable.from_state(replay["demo"])
        self._stage_two = bool(replay["stage_two"])
        self._update_credit = float(replay["update_credit"])

    def curriculum_callback(self) -> CurriculumCallback | None:
        """The driver's curriculum callback (None without a curriculum)."""
        return curriculum_callback(self)

    def maybe_enter_stage_two(self) -> bool:
        """RFCL's switch (``curriculum.schedule: staged``): when the reverse stage is done, the
        stage-1 replay joins the demos as offline data and the online table starts empty, so
        stage 2's forward episodes are sampled symmetrically against everything stage 1 saw.
        True on the step it happens."""
        if self._stage_two:
            return False
        callback = self.curriculum_callback()
        if callback is None or callback.stage != 2 or len(self.online_table) == 0:
            return False
        stage_one = self.online_table.sample_all()
        offline = stage_one
        if self.demo_table is not None:
            demos = self.demo_table.sample_all()
            offline = {c: np.concatenate([demos[c], stage_one[c]]) for c in demos}
        self.demo_table = TransitionTable(len(offline[Columns.REWARDS]), seed=self.config.seed)
        self.demo_table.add(offline)
        self.online_table = TransitionTable(self.online_table.capacity, seed=self.config.seed)
        self._stage_two = True
        logger.info(
            "RLPD stage 2: %d stage-1 transitions join the offline table (%d rows)",
            len(stage_one[Columns.REWARDS]),
            len(self.demo_table),
        )
        return True

    def demo_batch_size(self) -> int:
        """Demonstration transitions per train batch: round(demo_fraction · B)."""
        if self.demo_table is None:
            return 0
        return round(self.config.rlpd.demo_fraction * self.config.total_train_batch_size)

    def symmetric_batch(self, num_updates: int) -> dict[str, np.ndarray]:
        """``num_updates`` train batches back to back (rows ``[k·B, (k+1)·B)`` are batch k),
        each with exactly ``demo_batch_size()`` demo rows first, then online rows (RLPD's
        symmetric sampling)."""
        size = self.config.total_train_batch_size
        n_demo = self.demo_batch_size()
        n_online = size - n_demo
        parts = []
        online = self.online_table.sample(num_updates * n_online) if n_online else None
        demo = (
            self.demo_table.sample(num_updates * n_demo)
            if n_demo and self.demo_table is not None
            else None
        )
        for k in range(num_updates):
            if demo is not None:
                parts.append({c: v[k * n_demo : (k + 1) * n_demo] for c, v in demo.items()})
            if online is not None:
                parts.append({c: v[k * n_online : (k + 1) * n_online] for c, v in online.items()})
        return {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}

    def updates_due(self, env_steps: int) -> int:
        """Gradient steps owed after ``env_steps`` more sampled steps: ``utd_ratio`` per env
        step, the fractional remainder carried to the next training step (UTD 0.5: one step
        per two env steps)."""
        self._update_credit += self.config.rlpd.utd_ratio * env_steps
        due = int(self._update_credit)
        self._update_credit -= due
        return due

    @override(BidirSAC)
    def training_step(self) -> None:
        if not self.config.enable_env_runner_and_connector_v2:
            raise ValueError("BidirRLPD runs on RLlib's new API stack only")
        with self.metrics.log_time((TIMERS, ENV_RUNNER_SAMPLING_TIMER)):
            episodes, env_runner_results = synchronous_parallel_sample(
                worker_set=self.env_runner_group,
                concat=True,
                sample_timeout_s=self.config.sample_timeout_s,
                _uses_new_env_runners=True,
                _return_metrics=True,
            )
        self.metrics.aggregate(env_runner_results, key=ENV_RUNNER_RESULTS)
        # Before this step's rows go in, so the fresh online table is never empty.
        self.maybe_enter_stage_two()
        with self.metrics.log_time((TIMERS, REPLAY_BUFFER_ADD_DATA_TIMER)):
            added = self.online_table.add(transition_columns(episodes, **self.policy_columns))
        env_steps = self.metrics.peek(
            (ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0
        )
        if env_steps < self.config.num_steps_sampled_before_learning_starts:
            return
        num_updates = self.updates_due(added)
        if num_updates == 0:
            return
        with self.metrics.log_time((TIMERS, REPLAY_BUFFER_SAMPLE_TIMER)):
            columns = self.symmetric_batch(num_updates)
        batch = MultiAgentBatch(
            {DEFAULT_MODULE_ID: SampleBatch(columns)}, env_steps=len(columns[Columns.REWARDS])
        )
        timesteps = {
            NUM_ENV_STEPS_SAMPLED_LIFETIME: env_steps,
            NUM_AGENT_STEPS_SAMPLED_LIFETIME: self.metrics.peek(
                (ENV_RUNNER_RESULTS, NUM_AGENT_STEPS_SAMPLED_LIFETIME), default={}
            ),
        }
        with self.metrics.log_time((TIMERS, LEARNER_UPDATE_TIMER)):
            learner_results = self.learner_group.update(
                batch=batch,
                timesteps=timesteps,
                minibatch_size=self.config.total_train_batch_size,
                num_epochs=1,
                shuffle_batch_per_epoch=False,
            )
        self.metrics.aggregate(learner_results, key=LEARNER_RESULTS)
        with self.metrics.log_time((TIMERS, SYNCH_WORKER_WEIGHTS_TIMER)):
            self.env_runner_group.sync_weights(
                from_worker_or_learner_group=self.learner_group,
                policies=set(learner_results[0].keys()) - {ALL_MODULES},
                global_vars=None,
                inference_only=True,
            )


def policy_term_columns(
    action_space: gym.Space, penalty: Any, policy_penalty: bool
) -> dict[str, int | None]:
    """Which §VI.E inputs the transition tables must carry: A* masks (discrete) or a*
    (continuous) when the policy term is active, nothing otherwise."""
    if not policy_penalty_is_active(penalty, policy_penalty):
        return {"optimal_actions": None, "reference_action": None}
    if isinstance(action_space, gym.spaces.Discrete):
        return {"optimal_actions": int(action_space.n), "reference_action": None}
    return {"optimal_actions": None, "reference_action": int(np.prod(action_space.shape or ()))}
