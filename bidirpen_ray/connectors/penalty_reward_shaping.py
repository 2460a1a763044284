"""Learner connector: compute the bidirectional penalty of whole episodes, shape their rewards.

On-policy placement (docs/method.md "Where the penalty is computed"): the algorithm's Learner
prepends this piece to its learner pipeline in ``build()``, so it runs on the sampled episodes
*before* PPO's ``AddOneTsToEpisodesAndTruncate`` pads each episode with a bootstrap step and before
``GeneralAdvantageEstimation`` reads the rewards: GAE therefore sees ``r'_t = r_t − ρ · p_t``.
The rewards are written back into the episodes (``set_rewards``) because the batch's reward
column is built from the episodes later in the pipeline; the raw rewards are kept in
``episode.custom_data[RAW_REWARDS]``.

Inputs and arithmetic are :mod:`bidirpen_ray.penalty_inputs`, the code the env-side
:class:`~bidirpen_ray.envs.penalty_wrapper.PenaltyRewardWrapper` runs step by step, here on one
padded ``[B, T]`` batch of episode chunks: an episode chunk of ``T`` steps has ``T + 1`` infos;
step t compares the state it led to (info t + 1) with the time-aligned reference
``τ*[min(k, T*)]``, k that info's elapsed-step count, and is judged off-reference against A*_t /
a*_t of the state it started from (info t).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.utils.annotations import override

from bidirpen_ray import metrics as metrics_keys
from bidirpen_ray import penalties, penalty_inputs
from bidirpen_ray.specs import PenaltySpec

#: ``episode.custom_data`` key of the unshaped rewards.
RAW_REWARDS = "bidirpen_raw_rewards"
#: ``episode.custom_data`` key of the per-step penalty p_t (weighted, before ρ).
STEP_PENALTIES = "bidirpen_step_penalties"
#: Marks an episode whose rewards were already shaped (a second pass would shape them twice).
_SHAPED = "bidirpen_shaped"


class PenaltyRewardShaping(ConnectorV2):
    """Shape episode rewards with the per-step share of P_total (§III.B–C, §IV).

    Args:
        penalty: The experiment's :class:`~bidirpen_ray.specs.PenaltySpec`.
        shape_rewards: ``True``: write ``r − ρ·p`` into the episodes (penalty PPO). ``False``:
            only record p_t in ``custom_data[STEP_PENALTIES]`` as a cost (PPO-Lagrangian).
    """

    def __init__(
        self,
        input_observation_space: Any = None,
        input_action_space: Any = None,
        *,
        penalty: PenaltySpec,
        shape_rewards: bool = True,
        **kwargs: Any,
    ) -> None:
        super().__init__(input_observation_space, input_action_space, **kwargs)
        if not isinstance(penalty, PenaltySpec):
            raise TypeError(
                f"penalty must be a PenaltySpec (ExperimentConfig.penalty_spec()), got "
                f"{type(penalty).__name__}"
            )
        self.penalty = penalty
        self.shape_rewards = shape_rewards

    @override(ConnectorV2)
    def __call__(
        self,
        *,
        rl_module: Any,
        batch: dict[str, Any],
        episodes: list[Any],
        explore: bool | None = None,
        shared_data: dict[str, Any] | None = None,
        metrics: Any = None,
        **kwargs: Any,
    ) -> Any:
        todo = [
            ep
            for ep in self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False)
            if len(ep) > 0 and not ep.custom_data.get(_SHAPED)
        ]
        if not todo:
            return batch
        per_step, components = episode_penalties(todo, self.penalty)
        raw_returns, adjusted_returns, episode_costs = [], [], []
        for i, episode in enumerate(todo):
            n = len(episode)
            p_t = per_step[i, :n]
            # A copy: set_rewards below may write into the very buffer get_rewards returned.
            raw = np.array(episode.get_rewards(), dtype=np.float64, copy=True)
            episode.custom_data[RAW_REWARDS] = raw
            episode.custom_data[STEP_PENALTIES] = p_t
            episode.custom_data[_SHAPED] = True
            shaped = penalties.adjusted_rewards(raw, p_t, rho=self.penalty.rho)
            if self.shape_rewards:
                give_writable_rewards(episode)
                with warnings.catch_warnings():
                    # RLlib checks a numpy scalar against the reward Box on every set_rewards,
                    # which gymnasium answers with a "Casting input x" warning per episode.
                    warnings.filterwarnings("ignore", message=".*Casting input x to numpy array")
                    episode.set_rewards(new_data=shaped.astype(np.float32), at_indices=slice(0, n))
            if episode.t_started == 0 and episode.is_done:
                # Returns only of whole episodes: a chunk's sum is not an episode return.
                raw_returns.append(float(raw.sum()))
                adjusted_returns.append(float(shaped.sum()))
                episode_costs.append(float(p_t.sum()))
        if raw_returns:
            components[metrics_keys.RAW_RETURN_MEAN] = float(np.mean(raw_returns))
            components[metrics_keys.ADJUSTED_RETURN_MEAN] = float(np.mean(adjusted_returns))
            components[metrics_keys.EPISODE_COST_MEAN] = float(np.mean(episode_costs))
        if metrics is not None:
            for key, value in components.items():
                metrics.log_value(key, value, window=1)
        return batch


def give_writable_rewards(episode: Any) -> bool:
    """Make ``episode``'s reward buffer writable, copying only that buffer; True if it copied.

    Episodes that reach a learner through Ray's object store (remote EnvRunners, a remote
    learner) are unpickled zero-copy: their numpy arrays are read-only views of the object
    store, and ``set_rewards`` would fail with "assignment destination is read-only". Only the
    rewards are written here, so only their ``[lookback + T]`` floats are copied; observations,
    actions and infos stay shared with the object store.
    """
    buffer = episode.rewards
    data = buffer.data
    if isinstance(data, np.ndarray) and not data.flags.writeable:
        buffer.data = data.copy()
        return True
    return False


def episode_penalties(
    episodes: list[Any], penalty: PenaltySpec
) -> tuple[np.ndarray, dict[str, float]]:
    """Per-step penalty shares ``[B, T_max]`` of ``episodes`` and the batch's mean components.

    Returns:
        ``(p, components)``: ``p[b, t]`` is p_t of episode b (0 beyond its length);
        ``components`` maps metric keys (:mod:`bidirpen_ray.metrics`) to per-episode means of
        P_F^dev, P_R^dev, P^unused and P_total.

    Raises:
        ValueError: an episode's infos lack what ``penalty`` needs
            (:func:`~bidirpen_ray.penalty_inputs.check_infos`).
    """
    actions = [np.asarray(ep.get_actions()) for ep in episodes]
    discrete = bool(np.issubdtype(actions[0].dtype, np.integer))
    chunks = []
    for ep, taken in zip(episodes, actions, strict=True):
        infos = ep.get_infos()  # n + 1 infos for n steps
        penalty_inputs.check_infos(penalty, infos[0], discrete=discrete)
        chunks.append(
            penalty_inputs.episode_inputs(
                penalty,
                infos,
                taken,
                discrete=discrete,
                ends_episode=ep.is_terminated or ep.is_truncated,
            )
        )
    shares = penalty_inputs.batch_shares(penalty, chunks)
    is_reverse = shares.is_reverse
    dev_episode = shares.episode_deviation(penalty)
    components = {
        metrics_keys.PENALTY_TOTAL: float(shares.per_step.sum(axis=1).mean()),
        metrics_keys.PENALTY_UNUSED: float(np.mean(shares.episode_unused())),
    }
    if (~is_reverse).any():
        components[metrics_keys.PENALTY_DEV_FORWARD] = float(dev_episode[~is_reverse].mean())
    if is_reverse.any():
        components[metrics_keys.PENALTY_DEV_REVERSE] = float(dev_episode[is_reverse].mean())
    return shares.per_step, components
