"""Bidirectional-penalty SAC (§VI.E): RLlib's SAC with the penalty in the reward and in J_π.

The four configurations of Table I come from two switches:

* penalty: the EnvRunner-side :class:`~bidirpen_ray.envs.penalty_wrapper.PenaltyRewardWrapper`
  stores r' = r − ρ·p_t with every transition (``env_config[PENALTY_KEY]``), so the critic target
  ``y_t = r'_t + γ E[Q − α log π]`` of §VI.E is shaped; with ``policy_penalty`` the learner also
  adds the expected unused-action share of P_total to the policy loss
  (:mod:`~bidirpen_ray.algorithms.bidir_sac.policy_penalty`, the losses in
  :mod:`~bidirpen_ray.algorithms.bidir_sac.losses`). The learner reads the weights from
  the run's :class:`~bidirpen_ray.specs.LearnerSpec` (:mod:`bidirpen_ray.config.specs`).
* bidirectional: a share 1 − λ of the episodes starts in reverse (the curriculum reset wrapper's
  demo-state starts, tagged ``is_reverse``). SAC keeps one critic -- the task is the same in
  both directions, only the start differs -- and logs Q and the batch share per direction.

Replay: uniform (as in Haarnoja et al. 2018), :class:`~bidirpen_ray.algorithms.bidir_sac.
transition_replay_buffer.TransitionReplayBuffer` (an ``EpisodeReplayBuffer`` with a fast
transition sampler). RLlib 2.60's ``PrioritizedEpisodeReplayBuffer`` (SAC's default) drops the
infos of sampled transitions, and the policy term needs A*_s from them (see
:mod:`~bidirpen_ray.connectors.add_transition_penalty_to_batch`).
"""

from __future__ import annotations

import logging
from typing import Any

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.algorithms.sac import SAC, SACConfig
from ray.rllib.utils.annotations import override

from bidirpen_ray.algorithms.bidir_sac.policy_penalty import POLICY_TERM_UNUSED_MODE
from bidirpen_ray.algorithms.bidir_sac.transition_replay_buffer import TransitionReplayBuffer
from bidirpen_ray.config import schema
from bidirpen_ray.config.specs import learner_spec
from bidirpen_ray.envs.penalty_wrapper import PENALTY_KEY

logger = logging.getLogger(__name__)

#: Key of the replay buffer's contents in :meth:`BidirSAC.get_state`.
REPLAY_STATE = "bidirpen_replay"

#: RLlib's name of the uniform episode buffer (keeps the infos of sampled transitions).
EPISODE_REPLAY_BUFFER = "EpisodeReplayBuffer"


def keeps_infos(buffer_type: object) -> bool:
    """Whether replay buffer ``type`` hands out sampled transitions with both infos (2.60).

    Of the names ``SACConfig.validate`` accepts, only ``EpisodeReplayBuffer`` does: the
    prioritized buffers drop the infos unless sampled with ``include_infos=True``.
    """
    return buffer_type == EPISODE_REPLAY_BUFFER


class BidirSACConfig(SACConfig):
    """``SACConfig`` plus the experiment's SAC settings; learner :class:`BidirSACTorchLearner`.

    RLlib's own SAC fields (learning rates, τ, n-step, batch size, replay) are set from
    ``exp.algorithm.sac`` by the builder, where RLlib reads them; the rest of that section
    travels whole.

    Attributes:
        sac_settings: The experiment's ``algorithm.sac``
            (:class:`~bidirpen_ray.config.schema.SACConfig`), read through :attr:`sac`; its
            ``policy_penalty`` adds ρ · E_π[P_total] to the policy loss (§VI.E), acting only
            when the :class:`~bidirpen_ray.specs.LearnerSpec` has a penalty whose
            ``unused_mode`` is ``off_reference``.
        fast_transition_sampling: With replay type ``"EpisodeReplayBuffer"``, build the buffer
            as :class:`TransitionReplayBuffer` (same contents and transitions, ~3x faster
            sampling). A name, not the class, goes into ``replay_buffer_config``: RLlib 2.60's
            ``SACConfig.validate`` and ``Algorithm`` accept only its own buffer names there.
    """

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or BidirSAC)
        # An iteration ends after 100 sampled env steps, not after SAC's default of at least
        # one second as well: a wall-clock bound moves the iteration boundaries (where the
        # curriculum syncs and the env-step stop is checked) with the machine's load, so a
        # seeded run did not repeat.
        self.min_time_s_per_iteration = None
        self.min_sample_timesteps_per_iteration = 100
        self.sac_settings: schema.SACConfig | None = None
        self.fast_transition_sampling = True
        self.replay_buffer_config = {"type": "EpisodeReplayBuffer", "capacity": 100_000}

    @override(SACConfig)
    def training(
        self,
        *,
        sac_settings: schema.SACConfig | Any = NotProvided,
        fast_transition_sampling: bool | Any = NotProvided,
        **kwargs: Any,
    ) -> Any:
        """SAC's ``training()`` plus ``sac_settings``, ``fast_transition_sampling``."""
        super().training(**kwargs)
        if sac_settings is not NotProvided:
            self.sac_settings = sac_settings
        if fast_transition_sampling is not NotProvided:
            self.fast_transition_sampling = bool(fast_transition_sampling)
        return self

    @property
    def sac(self) -> schema.SACConfig:
        """The experiment's ``algorithm.sac``.

        Raises:
            ValueError: ``sac_settings`` was not given.
        """
        if not isinstance(self.sac_settings, schema.SACConfig):
            raise ValueError(
                f"{type(self).__name__}.sac_settings must be the experiment's algorithm.sac (a "
                f"schema SACConfig), got {type(self.sac_settings).__name__}; build the config "
                "with bidirpen_ray.runtime.bridge.build_algorithm_config"
            )
        return self.sac_settings

    @override(SACConfig)
    def get_default_learner_class(self) -> Any:
        if self.framework_str != "torch":
            raise ValueError(
                f"BidirSAC supports framework 'torch' only, got {self.framework_str!r}"
            )
        from bidirpen_ray.algorithms.bidir_sac.torch.bidir_sac_torch_learner import (
            BidirSACTorchLearner,
        )

        return BidirSACTorchLearner

    @override(SACConfig)
    def validate(self) -> None:
        """SAC's checks plus the settings and the penalty contract; every violation is a
        ``ValueError``. Ranges are the schema's (:mod:`bidirpen_ray.config.schema`)."""
        super().validate()
        policy_penalty = self.sac.policy_penalty
        buffer_type = self.replay_buffer_config.get("type")
        if not keeps_infos(buffer_type):
            raise ValueError(
                f"replay_buffer_config type {buffer_type!r} is not supported: the penalty "
                "columns are read from the infos of replayed transitions, which RLlib 2.60 keeps "
                "in EpisodeReplayBuffer, not in PrioritizedEpisodeReplayBuffer; use "
                "{'type': 'EpisodeReplayBuffer'} (the default)"
            )
        penalty = learner_spec(self.learner_config_dict).penalty
        env_penalty = self.env_config.get(PENALTY_KEY) if self.env_config else None
        if self.env_config and "name" in self.env_config and env_penalty != penalty:
            # The reward term (env side) and the policy term (learner side) must use one penalty.
            raise ValueError(
                "the penalty in env_config (reward shaping on the EnvRunner) differs from the "
                "LearnerSpec's (the §VI.E policy term): "
                f"{env_penalty!r} vs {penalty!r}"
            )
        if (
            policy_penalty
            and penalty is not None
            and penalty.unused_mode != POLICY_TERM_UNUSED_MODE
        ):
            logger.warning(
                "policy_penalty is on but penalty.unused_mode=%r has no per-state unused term; "
                "the §VI.E policy term is 0 (the reward term stays)",
                penalty.unused_mode,
            )


class BidirSAC(SAC):
    """SAC with bidirectional penalties (§VI.E); see :class:`BidirSACConfig`."""

    @classmethod
    @override(SAC)
    def get_default_config(cls) -> AlgorithmConfig:
        return BidirSACConfig()

    @override(SAC)
    def _create_local_replay_buffer_if_necessary(self, config: Any) -> Any:
        buffer_config = config.get("replay_buffer_config") or {}
        if (
            getattr(self.config, "fast_transition_sampling", False)
            and buffer_config.get("type") == EPISODE_REPLAY_BUFFER
        ):
            return make_transition_buffer(
                buffer_config, self.config.metrics_num_episodes_for_smoothing, self.config.seed
            )
        return super()._create_local_replay_buffer_if_necessary(config)

    @override(SAC)
    def get_state(
        self,
        components: Any = None,
        *,
        not_components: Any = None,
        **kwargs: Any,
    ) -> dict[str, Any]:
        """RLlib's state plus the replay buffer's contents.

        RLlib 2.x's new API stack leaves the replay out of an algorithm's state (only its old
        stack had ``store_buffer_in_checkpoints``), so a resumed trial would go on learning from
        an empty buffer: an off-policy run restarted, not continued. The whole-state request
        (``components=None``, what ``save_to_path`` makes) carries it; requests for named
        components do not.
        """
        state = super().get_state(components, not_components=not_components, **kwargs)
        if components is None:
            replay = self.replay_state()
            if replay is not None:
                state[REPLAY_STATE] = replay
        return state

    @override(SAC)
    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        if REPLAY_STATE in state:
            self.load_replay_state(state[REPLAY_STATE])

    def replay_state(self) -> Any:
        """What this algorithm replays from, for a checkpoint (None: nothing to keep)."""
        return None if self.local_replay_buffer is None else self.local_replay_buffer.get_state()

    def load_replay_state(self, replay: Any) -> None:
        """Restore :meth:`replay_state`'s value."""
        if self.local_replay_buffer is not None:
            self.local_replay_buffer.set_state(replay)


def make_transition_buffer(
    buffer_config: dict[str, Any],
    metrics_num_episodes_for_smoothing: int,
    seed: int | None = None,
) -> TransitionReplayBuffer:
    """The :class:`TransitionReplayBuffer` an ``EpisodeReplayBuffer`` config describes, its
    sampling seeded with the algorithm's ``seed``."""
    kwargs = {key: value for key, value in buffer_config.items() if key != "type"}
    kwargs["metrics_num_episodes_for_smoothing"] = metrics_num_episodes_for_smoothing
    kwargs.setdefault("seed", seed)
    return TransitionReplayBuffer(**kwargs)
