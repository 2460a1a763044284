"""Learner connector: the stored penalty data of replayed transitions as batch columns (§VI.E).

Off-policy placement (README "Method", where the penalty is computed): the env wrapper
(:class:`~bidirpen_ray.envs.penalty_wrapper.PenaltyRewardWrapper`) shapes every reward on the
EnvRunner side and writes the step's penalty into its info. The replay buffer hands the learner
one-transition n-step episodes ``(o_t, a_t, Σ r', o_{t+n})`` whose two infos are those of o_t and
o_{t+n} -- RLlib 2.60's ``EpisodeReplayBuffer`` keeps both, its ``PrioritizedEpisodeReplayBuffer``
drops them unless ``include_infos=True``, which DQN/SAC's ``training_step`` never passes. So the
SAC-family configs replay from an ``EpisodeReplayBuffer`` (subclass) and this piece reads:

* ``OPTIMAL_ACTIONS``: A*_{s_t}, the optimal-action mask of the state the transition *starts*
  from (the start info; for t = 0 the reset info), ``bool [B, A]``, the input of the §VI.E policy
  term ``Σ_a π(a|s_t) · C_unused · 1(a ∉ A*_{s_t})``;
* ``STEP_PENALTY``: p of the transition's last step (the end info; for n = 1 exactly p_t, before
  ρ), ``float32 [B]``, 0 where the env has no penalty wrapper. The reward column already holds
  r' = r − ρ·p, so this column is only logged (it proves the penalty reached the learner).

Works for whole episodes as well (every step t of an episode of length T: start info t, end info
t + 1). Placed before ``BatchIndividualItems``, where columns are still per-episode lists.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.utils.annotations import override

from bidirpen_ray import info_keys

#: Batch column: A*_{s_t} of each transition's start state, ``bool [B, A]`` (named as its info).
OPTIMAL_ACTIONS = info_keys.OPTIMAL_ACTIONS
#: Batch column: a*_t of each transition's start state (continuous actions), ``float32 [B, D]``.
REFERENCE_ACTION = info_keys.REFERENCE_ACTION
#: Batch column: the stored per-step penalty p of each transition (before ρ), ``float32 [B]``,
#: from the info :data:`~bidirpen_ray.info_keys.STEP_PENALTY` that
#: :class:`~bidirpen_ray.envs.penalty_wrapper.PenaltyRewardWrapper` writes.
STEP_PENALTY = "step_penalty"


class AddTransitionPenaltyToBatch(ConnectorV2):
    """Write ``OPTIMAL_ACTIONS`` (optional) and ``STEP_PENALTY`` for every replayed transition.

    Args:
        input_observation_space: Passed to ``ConnectorV2``.
        input_action_space: Passed to ``ConnectorV2``.
        num_actions: |A| of the discrete action set; ``None`` (continuous actions, or no policy
            penalty) skips the ``OPTIMAL_ACTIONS`` column.
        action_dim: D of a continuous action space whose policy term is on: also write
            ``REFERENCE_ACTION`` (a*_t of the start info); ``None`` skips it.

    Raises:
        ValueError: at call time, when ``num_actions`` is set and a start info lacks
            ``optimal_actions`` or holds a mask of another length (the env does not implement
            the penalty info contract of :mod:`bidirpen_ray.info_keys`).
    """

    def __init__(
        self,
        input_observation_space: Any = None,
        input_action_space: Any = None,
        *,
        num_actions: int | None = None,
        action_dim: int | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self.num_actions = num_actions
        self.action_dim = action_dim

    @override(ConnectorV2)
    def __call__(
        self,
        *,
        rl_module: Any,
        batch: dict[str, Any],
        episodes: list[Any],
        explore: bool | None = None,
        shared_data: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> Any:
        for episode in self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False):
            n = len(episode)
            start_infos = episode.get_infos(slice(0, n))
            end_infos = episode.get_infos(slice(1, n + 1))
            penalties = np.asarray(
                [float(info.get(info_keys.STEP_PENALTY, 0.0)) for info in end_infos],
                dtype=np.float32,
            )
            self.add_n_batch_items(
                batch,
                STEP_PENALTY,
                items_to_add=penalties,
                num_items=n,
                single_agent_episode=episode,
            )
            if self.num_actions is not None:
                self.add_n_batch_items(
                    batch,
                    OPTIMAL_ACTIONS,
                    items_to_add=stack_start_infos(
                        start_infos, OPTIMAL_ACTIONS, (self.num_actions,), bool, "A*_s from the env"
                    ),
                    num_items=n,
                    single_agent_episode=episode,
                )
            if self.action_dim is not None:
                self.add_n_batch_items(
                    batch,
                    REFERENCE_ACTION,
                    items_to_add=stack_start_infos(
                        start_infos,
                        REFERENCE_ACTION,
                        (self.action_dim,),
                        np.float32,
                        "a*_t from the demos (penalty on, a demo file)",
                    ),
                    num_items=n,
                    single_agent_episode=episode,
                )
        return batch


def stack_start_infos(
    infos: list[dict[str, Any]], key: str, shape: tuple[int, ...], dtype: Any, source: str
) -> np.ndarray:
    """``info[key]`` of every transition's start info, stacked ``[len(infos), *shape]``: the
    inputs of the §VI.E policy term (A*_s masks, a*_t reference actions).

    Raises:
        ValueError: an info lacks ``key`` (the message names ``source``, where it comes from)
            or holds a value of another shape.
    """
    out = np.zeros((len(infos), *shape), dtype=dtype)
    for i, info in enumerate(infos):
        if key not in info:
            raise ValueError(
                f"a transition's start info has no {key!r} (keys: {sorted(info)}); the SAC "
                f"policy penalty (§VI.E) needs {source}. Use an env and demos that report it, "
                "or set algorithm.sac.policy_penalty: false to keep the reward term only"
            )
        value = np.asarray(info[key], dtype=dtype)
        if value.shape != shape:
            raise ValueError(f"{key!r} must have shape {shape}, got {value.shape}")
        out[i] = value
    return out
