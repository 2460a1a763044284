"""Uniform replay of n-step transitions that keeps both infos, without RLlib's slicing overhead.

SAC's learner needs one-transition episodes ``(o_t, a_t, Σ_k γ^k r'_{t+k}, o_{t+n})`` whose
infos are those of o_t and o_{t+n}: the penalty columns of §VI.E are read from them
(:mod:`~bidirpen_ray.connectors.add_transition_penalty_to_batch`). RLlib 2.60's
``EpisodeReplayBuffer`` builds each such item by ``episode.slice()`` and then a second episode
(~0.5–0.9 ms per transition on this machine, most of a SAC update for a batch of 64; RLPD draws
``utd_ratio`` batches per step); its ``PrioritizedEpisodeReplayBuffer`` builds them directly but
drops the infos. :class:`TransitionReplayBuffer` builds them directly *with* both infos, as
``EpisodeReplayBuffer`` would, and falls back to it for anything else (sequences, random n).

Differences from ``EpisodeReplayBuffer``: a transition that reaches the episode's end before n
steps carries its true step count in ``n_step`` (so a truncated one bootstraps with γ^k, not
γ^n), the sampled episodes carry no observation/action spaces, and the sampling generator is
seeded (``seed``; RLlib 2.60 draws it from OS entropy, so a seeded SAC run did not repeat) and
kept in the buffer's state, so a resumed trial draws what the uninterrupted one would.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.core import DEFAULT_AGENT_ID, DEFAULT_MODULE_ID
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.utils.annotations import override
from ray.rllib.utils.replay_buffers.episode_replay_buffer import EpisodeReplayBuffer

#: Key of the sampling generator's state in :meth:`TransitionReplayBuffer.get_state`.
RNG_STATE = "bidirpen_rng_state"


class TransitionReplayBuffer(EpisodeReplayBuffer):
    """``EpisodeReplayBuffer`` with a fast path for uniform n-step transition sampling.

    Args:
        seed: Seeds the generator that picks the transitions (``None``: OS entropy, RLlib's
            behaviour). Other arguments: ``EpisodeReplayBuffer``'s.
    """

    def __init__(self, *args: Any, seed: int | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.rng = np.random.default_rng(seed)

    @override(EpisodeReplayBuffer)
    def get_state(self) -> dict[str, Any]:
        return {**super().get_state(), RNG_STATE: self.rng.bit_generator.state}

    @override(EpisodeReplayBuffer)
    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        if RNG_STATE in state:  # checkpoints written before the generator was kept lack it
            self.rng.bit_generator.state = state[RNG_STATE]

    @override(EpisodeReplayBuffer)
    def _sample_episodes(
        self,
        num_items: int | None = None,
        *,
        batch_size_B: int | None = None,
        batch_length_T: int | None = None,
        n_step: int | tuple[int, int] | None = None,
        gamma: float = 0.99,
        include_infos: bool = False,
        include_extra_model_outputs: bool = False,
        to_numpy: bool = False,
        lookback: int = 1,
        min_batch_length_T: int = 0,
        **kwargs: Any,
    ) -> list[SingleAgentEpisode]:
        if (
            batch_length_T
            or min_batch_length_T
            or include_extra_model_outputs
            or not isinstance(n_step, int)
        ):
            return super()._sample_episodes(
                num_items,
                batch_size_B=batch_size_B,
                batch_length_T=batch_length_T,
                n_step=n_step,
                gamma=gamma,
                include_infos=include_infos,
                include_extra_model_outputs=include_extra_model_outputs,
                to_numpy=to_numpy,
                lookback=lookback,
                min_batch_length_T=min_batch_length_T,
                **kwargs,
            )
        size = int(num_items or batch_size_B or self.batch_size_B)
        self._last_sampled_indices: list[int] = []
        sampled: list[SingleAgentEpisode] = []
        episode_ids: set[int] = set()
        step_ids: set[tuple[int, int]] = set()
        n_steps = 0
        for choice in self.rng.integers(len(self._indices), size=size):
            episode_index, t = self._indices[int(choice)]
            episode = self.episodes[episode_index - self._num_episodes_evicted]
            end = min(t + n_step, len(episode))
            rewards = episode.get_rewards(slice(t, end))
            reward = sum(float(r) * gamma**k for k, r in enumerate(rewards))
            at_end = end == len(episode)
            sampled.append(
                SingleAgentEpisode(
                    id_=episode.id_,
                    observations=[episode.get_observations(t), episode.get_observations(end)],
                    infos=[episode.get_infos(t), episode.get_infos(end)],
                    actions=[episode.get_actions(t)],
                    rewards=[reward],
                    terminated=at_end and episode.is_terminated,
                    truncated=at_end and episode.is_truncated,
                    extra_model_outputs={"n_step": [end - t], "weights": [1.0]},
                    t_started=t,
                    len_lookback_buffer=0,
                )
            )
            episode_ids.add(episode_index)
            step_ids.add((episode_index, t))
            n_steps += end - t
        self.sampled_timesteps += size
        self._update_sample_metrics(
            num_env_steps_sampled=size,
            num_episodes_per_sample=len(episode_ids),
            num_env_steps_per_sample=len(step_ids),
            sampled_n_step=n_steps / size,
            num_resamples=0,
            agent_to_num_steps_sampled={DEFAULT_AGENT_ID: size},
            agent_to_num_episodes_per_sample={DEFAULT_AGENT_ID: len(episode_ids)},
            agent_to_num_steps_per_sample={DEFAULT_AGENT_ID: len(step_ids)},
            agent_to_sampled_n_step={DEFAULT_AGENT_ID: n_steps / size},
            agent_to_num_resamples={DEFAULT_AGENT_ID: 0},
            module_to_num_steps_sampled={DEFAULT_MODULE_ID: size},
            module_to_num_episodes_per_sample={DEFAULT_MODULE_ID: len(episode_ids)},
            module_to_num_steps_per_sample={DEFAULT_MODULE_ID: len(step_ids)},
            module_to_sampled_n_step={DEFAULT_MODULE_ID: n_steps / size},
            module_to_num_resamples={DEFAULT_MODULE_ID: 0},
        )
        return sampled
