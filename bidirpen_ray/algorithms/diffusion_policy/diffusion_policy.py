"""Diffusion Policy with bidirectional penalties (§VI.C; docs/method.md, "Diffusion Policy").

Chi et al.'s Diffusion Policy is imitation: DDPM over action chunks conditioned on the last
observations, trained on demonstrations. One training step (:meth:`DiffusionPolicy.training_step`):

1. With self-imitation on (``algorithm.dp.self_imitation``, every Table I configuration): sample
   whole episodes with the current policy (chunked execution in the EnvRunners; reverse starts
   from the curriculum when bidirectional is on, scored against the suffix reference), and add
   the windows of every successful one to the training set next to the demos, weighted
   ``exp(−ρ · P_total / T)`` with the P_total every algorithm uses (the env's penalty wrapper
   reports p_t per step; ω_F / ω_R inside p_t weigh the two directions). Off (the reference row
   "plain DP"): nothing is sampled.
2. ``gradient_steps_per_iteration`` gradient steps on minibatches of the training set, read
   through Ray Data (a ``ray.data.Dataset`` of windows handed to the learners as
   ``data_iterators``, RLlib's offline path; shuffled by Ray Data's local shuffle buffer).
3. Sync the (EMA) weights to the EnvRunners.

The demos are the experiment's one demo dataset (:class:`~bidirpen_ray.specs.DemoSpec`), read as
episodes of the training env by the same conversion RLPD uses (controller and spaces checked,
φ / τ* / a* in the infos, p_t by the one penalty path), so demos and rollouts are scored alike.
Observation and action limits for the [−1, 1] normalisation come from the demos.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import ray
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.env import INPUT_ENV_SINGLE_SPACES
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    LEARNER_RESULTS,
    LEARNER_UPDATE_TIMER,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    TIMERS,
)

from bidirpen_ray import info_keys
from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_learner import (
    DATASET_VERSION_KWARG,
)
from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module import (
    DP_SETTINGS_KEY,
    SEED_KEY,
    DiffusionPolicyTorchRLModule,
)
from bidirpen_ray.algorithms.diffusion_policy.windows import (
    ACTIONS,
    OBS,
    Horizons,
    concat_windows,
    episode_weight,
    episode_windows,
)
from bidirpen_ray.algorithms.sampling import sample_env_steps, sync_inference_weights
from bidirpen_ray.config.schema import DiffusionPolicySettings
from bidirpen_ray.config.specs import learner_spec
from bidirpen_ray.demos.cache import load_run_demos
from bidirpen_ray.specs import DemoSpec, PenaltySpec

logger = logging.getLogger(__name__)

#: ``info_keys`` the windows read from an episode.
_STEP_PENALTY = info_keys.STEP_PENALTY
_REFERENCE_ACTION = info_keys.REFERENCE_ACTION

#: Ray Data's local shuffle buffer holds at most this many windows.
SHUFFLE_BUFFER_MAX = 50_000

#: Metrics of the training set (logged every iteration, as ``learners/<name>``).
DEMO_WINDOWS = "dp_demo_windows"
ROLLOUT_WINDOWS = "dp_rollout_windows"
SUCCESSFUL_ROLLOUTS = "dp_successful_rollouts_added"


class DiffusionPolicyConfig(AlgorithmConfig):
    """Diffusion Policy's RLlib config (Chi et al. 2023; §VI.C).

    Attributes:
        dp_settings: ``algorithm.dp``, whole (:class:`~bidirpen_ray.config.schema.
            DiffusionPolicySettings`: horizons, schedule, UNet, optimiser, EMA, self-imitation);
            read through :attr:`dp`. The module gets it in its ``model_config``, the learner
            through this config. ``None`` until :func:`~bidirpen_ray.algorithms.diffusion_policy.
            builder.diffusion_policy_config` sets it; :meth:`validate` refuses ``None``.
        demos: The run's demos (:class:`~bidirpen_ray.specs.DemoSpec`): its first
            ``env.num_demos`` are trained on.
        control_mode: The training env's controller (decides the chunk padding).

    RLlib's own ``lr`` and ``train_batch_size_per_learner`` carry ``algorithm.dp.lr`` and
    ``algorithm.dp.batch_size`` (the builder sets them).
    """

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or DiffusionPolicy)
        self.dp_settings: DiffusionPolicySettings | None = None
        self.demos: DemoSpec | None = None
        self.control_mode: str | None = None
        # Fragments, assembled into whole episodes on the driver (EpisodeAssembler says why not
        # complete_episodes): a rollout joins the training set once its outcome is known.
        self.batch_mode = "truncate_episodes"
        # The module emits env actions itself (denormalised and clipped to the box).
        self.normalize_actions = False

    @override(AlgorithmConfig)
    def training(
        self,
        *,
        dp_settings: DiffusionPolicySettings | Any = NotProvided,
        demos: DemoSpec | Any = NotProvided,
        control_mode: str | Any | None = NotProvided,
        **kwargs: Any,
    ) -> Any:
        """``AlgorithmConfig.training`` plus ``algorithm.dp`` (whole), the demos and the
        controller."""
        super().training(**kwargs)
        if dp_settings is not NotProvided:
            self.dp_settings = dp_settings
        if demos is not NotProvided:
            self.demos = demos
        if control_mode is not NotProvided:
            self.control_mode = control_mode
        return self

    @property
    def dp(self) -> DiffusionPolicySettings:
        """``algorithm.dp``; a clear error where the config was not built from an experiment."""
        if self.dp_settings is None:
            raise ValueError(
                "DiffusionPolicyConfig has no algorithm.dp settings: build it with "
                "diffusion_policy_config(exp), or pass training(dp_settings=...)"
            )
        return self.dp_settings

    @property
    def horizons(self) -> Horizons:
        return Horizons.of(self.dp)

    @override(AlgorithmConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        return RLModuleSpec(module_class=DiffusionPolicyTorchRLModule)

    @override(AlgorithmConfig)
    def get_default_learner_class(self) -> Any:
        if self.framework_str != "torch":
            raise ValueError(
                f"Diffusion Policy supports framework 'torch' only, got {self.framework_str!r}"
            )
        from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_learner import (
            DiffusionPolicyTorchLearner,
        )

        return DiffusionPolicyTorchLearner

    @property
    @override(AlgorithmConfig)
    def _model_config_auto_includes(self) -> dict[str, Any]:
        return super()._model_config_auto_includes | {
            DP_SETTINGS_KEY: self.dp,
            SEED_KEY: self.seed,
        }

    @override(AlgorithmConfig)
    def validate(self) -> None:
        """RLlib's checks plus what ``algorithm.dp``'s schema cannot see; every violation is a
        ``ValueError``."""
        super().validate()
        self.dp  # noqa: B018 -- refuses a config without algorithm.dp
        if self.demos is None:
            raise ValueError("Diffusion Policy trains on demos: set its demo dataset (DemoSpec)")
        if self.action_space is not None and not isinstance(self.action_space, gym.spaces.Box):
            raise ValueError(
                "Diffusion Policy needs a continuous (Box) action space, got "
                f"{type(self.action_space).__name__}"
            )


@dataclass
class FinishedEpisode:
    """A whole episode as arrays: ``obs [L + 1, D]``, ``actions [L, A]``, ``infos [L + 1]``."""

    obs: np.ndarray
    actions: np.ndarray
    infos: list[dict[str, Any]]

    @classmethod
    def of(cls, episode: SingleAgentEpisode) -> FinishedEpisode:
        return cls(
            np.asarray(episode.get_observations(), dtype=np.float32),
            np.asarray(episode.get_actions(), dtype=np.float32),
            list(episode.get_infos()),
        )

    @property
    def succeeded(self) -> bool:
        """Success-at-end (the last step's ``success`` info)."""
        return bool(self.infos and self.infos[-1].get(info_keys.SUCCESS, False))


class EpisodeAssembler:
    """Whole episodes from the chunks EnvRunners return (``truncate_episodes`` sampling).

    RLlib's ``complete_episodes`` sampling cannot be used here: in Ray 2.60 every
    ``sample(num_episodes=…)`` call marks the env for an initial reset, and the next call resets
    it with the EnvRunner's fixed seed -- every rollout would replay the same first episode
    (measured: 8 of 8 episodes forward from one reset seed). Chunks of one episode share its
    id; a chunk's ``obs[0]`` / ``infos[0]`` repeat the previous chunk's last ones.
    """

    def __init__(self) -> None:
        self._open: dict[str, FinishedEpisode] = {}

    def add(self, chunks: list[SingleAgentEpisode]) -> list[FinishedEpisode]:
        """Take this sample's chunks; returns the episodes they finished."""
        finished = []
        for chunk in chunks:
            part = FinishedEpisode.of(chunk)
            known = self._open.pop(chunk.id_, None)
            if known is not None:
                part = FinishedEpisode(
                    np.concatenate([known.obs, part.obs[1:]]),
                    np.concatenate([known.actions, part.actions]),
                    known.infos + part.infos[1:],
                )
            if chunk.is_done:
                finished.append(part)
            else:
                self._open[chunk.id_] = part
        return finished


def episode_to_windows(
    episode: FinishedEpisode,
    horizons: Horizons,
    penalty: PenaltySpec | None,
    control_mode: str | None,
    *,
    is_demo: bool,
) -> dict[str, np.ndarray]:
    """The windows of a finished episode, weighted ``exp(−ρ · P_total / T)`` (1 without penalty),
    with a* where every step's info carries it."""
    weight = 1.0
    if penalty is not None:
        p_t = np.array(
            [float(i.get(_STEP_PENALTY, 0.0)) for i in episode.infos[1:]], dtype=np.float64
        )
        weight = episode_weight(p_t, penalty.rho)
    reference = None
    if penalty is not None:
        refs = [i.get(_REFERENCE_ACTION) for i in episode.infos[: len(episode.actions)]]
        if all(r is not None for r in refs):
            reference = np.asarray(refs, dtype=np.float32)
    return episode_windows(
        episode.obs,
        episode.actions,
        horizons,
        weight=weight,
        reference_actions=reference,
        control_mode=control_mode,
        is_demo=is_demo,
    )


def windows_dataset(windows: dict[str, np.ndarray]) -> ray.data.Dataset:
    """A Ray Data dataset of windows, columns named ``<module id>/<column>`` (RLlib's offline
    batch layout; ``obs`` and ``actions`` under RLlib's column names)."""
    import pyarrow as pa
    from ray.data.extensions import ArrowTensorArray

    names = {OBS: Columns.OBS, ACTIONS: Columns.ACTIONS}
    columns = {
        f"{DEFAULT_MODULE_ID}/{names.get(c, c)}": (
            ArrowTensorArray.from_numpy(v) if v.ndim > 1 else pa.array(v)
        )
        for c, v in windows.items()
    }
    return ray.data.from_arrow(pa.table(columns))


class DiffusionPolicy(Algorithm):
    """Diffusion Policy with bidirectional penalties; see the module docstring."""

    config: DiffusionPolicyConfig

    @classmethod
    @override(Algorithm)
    def get_default_config(cls) -> AlgorithmConfig:
        return DiffusionPolicyConfig()

    @override(Algorithm)
    def setup(self, config: AlgorithmConfig) -> None:
        super().setup(config)
        from bidirpen_ray.algorithms.demo_episodes import demo_episodes_for

        obs_space, action_space = self.env_runner_group.get_spaces()[INPUT_ENV_SINGLE_SPACES]
        self.penalty = learner_spec(self.config.learner_config_dict).penalty
        spec = self.config.demos
        if spec is None:  # validate() refuses this; kept for the type checker
            raise ValueError("Diffusion Policy needs demos")
        demos = load_run_demos(spec)
        demo_episodes = [
            FinishedEpisode.of(e)
            for e in demo_episodes_for(
                demos,
                len(demos.trajectories),
                self.penalty,
                obs_space,
                action_space,
                self.config.env_config,
            )
        ]
        horizons = self.config.horizons
        self.demo_windows = concat_windows(
            [
                episode_to_windows(
                    e, horizons, self.penalty, self.config.control_mode, is_demo=True
                )
                for e in demo_episodes
            ]
        )
        self.rollout_windows: deque[dict[str, np.ndarray]] = deque()
        self._rollout_count = 0
        self._dataset: ray.data.Dataset | None = None
        self._iterators: list[Any] | None = None
        self._dataset_version = 0
        self.assembler = EpisodeAssembler()
        obs = np.concatenate([e.obs for e in demo_episodes])
        acts = np.concatenate([e.actions for e in demo_episodes])
        limits = (obs.min(0), obs.max(0), acts.min(0), acts.max(0))
        self.learner_group.foreach_learner(
            lambda learner, lim=limits: (
                learner.module[DEFAULT_MODULE_ID].unwrapped().set_normalizer(*lim)
            )
        )
        self._sync_weights()
        logger.info(
            "Diffusion Policy: %d demos of %s, %d training windows",
            len(demo_episodes),
            spec.path,
            len(self.demo_windows[OBS]),
        )

    @override(Algorithm)
    def cleanup(self) -> None:
        """Close the learners' Ray Data iterators, then RLlib's clean-up."""
        if getattr(self, "learner_group", None) is not None:
            self.learner_group.foreach_learner(lambda learner: learner.release_data_iterator())
        super().cleanup()

    def _sync_weights(self) -> None:
        sync_inference_weights(self)

    def add_rollouts(self, chunks: list[SingleAgentEpisode]) -> int:
        """Assemble ``chunks`` into episodes and add the windows of every successful finished
        one; returns how many joined."""
        added = 0
        for episode in self.assembler.add(chunks):
            if not episode.succeeded:
                continue
            self.rollout_windows.append(
                episode_to_windows(
                    episode,
                    self.config.horizons,
                    self.penalty,
                    self.config.control_mode,
                    is_demo=False,
                )
            )
            self._rollout_count += len(self.rollout_windows[-1][OBS])
            added += 1
        while self._rollout_count > self.config.dp.rollout_capacity and self.rollout_windows:
            self._rollout_count -= len(self.rollout_windows.popleft()[OBS])
        if added:
            self._dataset = None
            self._iterators = None
        return added

    def training_windows(self) -> dict[str, np.ndarray]:
        """Demos and the kept rollouts, as one set of columns."""
        return concat_windows([self.demo_windows, *self.rollout_windows])

    def dataset(self) -> ray.data.Dataset:
        """The training set as a Ray Data dataset (rebuilt when rollouts joined)."""
        if self._dataset is None:
            self._dataset = windows_dataset(self.training_windows()).materialize()
        return self._dataset

    def data_iterators(self) -> list[Any]:
        """One iterator per learner (``streaming_split`` with remote learners), kept until the
        training set changes: the learners then go on where the last update stopped, mid-epoch,
        instead of starting every ``train()`` call at the same first batches."""
        if self._iterators is None:
            dataset = self.dataset()
            shards = max(1, self.config.num_learners)
            self._iterators = (
                [dataset.iterator()]
                if shards == 1
                else list(dataset.streaming_split(shards, equal=True))
            )
            self._dataset_version += 1
        return self._iterators

    @override(Algorithm)
    def training_step(self) -> None:
        if not self.config.enable_env_runner_and_connector_v2:
            raise ValueError("Diffusion Policy runs on RLlib's new API stack only")
        if self.config.dp.self_imitation:
            episodes = sample_env_steps(self, self.config.dp.rollout_steps_per_iteration)
            added = self.add_rollouts(episodes)
            self.metrics.log_value((LEARNER_RESULTS, SUCCESSFUL_ROLLOUTS), added, reduce="sum")
        # Under the learners' results (what the project's reports and MLflow keep).
        self.metrics.log_value(
            (LEARNER_RESULTS, DEMO_WINDOWS), len(self.demo_windows[OBS]), window=1
        )
        self.metrics.log_value((LEARNER_RESULTS, ROLLOUT_WINDOWS), self._rollout_count, window=1)
        timesteps = {
            NUM_ENV_STEPS_SAMPLED_LIFETIME: self.metrics.peek(
                (ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0
            )
        }
        with self.metrics.log_time((TIMERS, LEARNER_UPDATE_TIMER)):
            iterators = self.data_iterators()
            learner_results = self.learner_group.update(
                data_iterators=iterators,
                timesteps=timesteps,
                num_iters=self.config.dp.gradient_steps_per_iteration,
                minibatch_size=self.config.train_batch_size_per_learner,
                drop_last=True,
                # The whole training set (windows are small), unseeded: with a seed Ray Data
                # repeats one order every epoch, so batch order is not reproducible by seed.
                local_shuffle_buffer_size=min(self.dataset().count(), SHUFFLE_BUFFER_MAX),
                **{DATASET_VERSION_KWARG: self._dataset_version},
            )
        self.metrics.aggregate(learner_results, key=LEARNER_RESULTS)
        self._sync_weights()
