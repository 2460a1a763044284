"""Learner connector: compute the bidirectional penalty of whole episodes, shape their rewards.

On-policy placement (DESIGN.md "RLlib"): the algorithm's Learner prepends this piece to its learner
pipeline in ``build()``, so it runs on the sampled episodes *before* PPO's
``AddOneTsToEpisodesAndTruncate`` pads each episode with a bootstrap step and before
``GeneralAdvantageEstimation`` reads the rewards: GAE therefore sees ``r'_t = r_t − ρ · p_t``.
The rewards are written back into the episodes (``set_rewards``) because the batch's reward
column is built from the episodes later in the pipeline; the raw rewards are kept in
``episode.custom_data[RAW_REWARDS]``.

All arithmetic is :mod:`bidirpen_ray.penalties` on one padded ``[B, T]`` batch of episodes.
Inputs come from the infos (:mod:`bidirpen_ray.envs.info_keys`): an episode chunk of ``T`` steps
has ``T + 1`` infos; step t compares the state it led to (info t + 1) with the time-aligned
reference ``τ*[min(k, T*)]``, k that info's elapsed-step count, and is judged off-reference
against the optimal actions of the state it started from (info t).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.utils.annotations import override

from bidirpen_ray import metrics as metrics_keys
from bidirpen_ray import penalties
from bidirpen_ray.envs import info_keys

#: ``episode.custom_data`` key of the unshaped rewards.
RAW_REWARDS = "bidirpen_raw_rewards"
#: ``episode.custom_data`` key of the per-step penalty p_t (weighted, before ρ).
STEP_PENALTIES = "bidirpen_step_penalties"
#: Marks an episode whose rewards were already shaped (a second pass would shape them twice).
_SHAPED = "bidirpen_shaped"


class PenaltyRewardShaping(ConnectorV2):
    """Shape episode rewards with the per-step share of P_total (§III.B–C, §IV).

    Args:
        penalty: The experiment's ``penalty`` section as a dict (``bridge.penalty_settings``).
        shape_rewards: ``True``: write ``r − ρ·p`` into the episodes (penalty PPO). ``False``:
            only record p_t in ``custom_data[STEP_PENALTIES]`` as a cost (PPO-Lagrangian).
    """

    def __init__(
        self,
        input_observation_space: Any = None,
        input_action_space: Any = None,
        *,
        penalty: dict[str, Any],
        shape_rewards: bool = True,
        **kwargs: Any,
    ) -> None:
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self.penalty = dict(penalty)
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
            shaped = penalties.adjusted_rewards(raw, p_t, rho=self.penalty["rho"])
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
    episodes: list[Any], penalty: dict[str, Any]
) -> tuple[np.ndarray, dict[str, float]]:
    """Per-step penalty shares ``[B, T_max]`` of ``episodes`` and the batch's mean components.

    Returns:
        ``(p, components)``: ``p[b, t]`` is p_t of episode b (0 beyond its length);
        ``components`` maps metric keys (:mod:`bidirpen_ray.metrics`) to per-episode means of
        P_F^dev, P_R^dev, P^unused and P_total.
    """
    lengths = np.array([len(ep) for ep in episodes])
    B, T = len(episodes), int(lengths.max())
    mask = np.arange(T)[None, :] < lengths[:, None]
    first_infos = [ep.get_infos(0) for ep in episodes]
    is_reverse = np.array([bool(info[info_keys.IS_REVERSE]) for info in first_infos])

    feature_dim = np.asarray(first_infos[0][info_keys.POSITION]).shape[-1]
    states = np.zeros((B, T, feature_dim))
    aligned = np.zeros((B, T, feature_dim))
    unused_mode = penalty["unused_mode"]
    off_reference = unused_mode == "off_reference"
    discrete = info_keys.OPTIMAL_ACTIONS in first_infos[0]
    if off_reference and not discrete and info_keys.REFERENCE_ACTION not in first_infos[0]:
        raise ValueError(
            "penalty.unused_mode 'off_reference' needs the env to report optimal_actions "
            "(discrete actions) or reference_action (demos recorded in the env's control mode); "
            "use penalty.unused_mode: none, or demos in the training control mode"
        )
    if unused_mode == "coverage" and not discrete:
        raise ValueError("penalty.unused_mode 'coverage' needs a discrete action set (§III.D)")
    actions: np.ndarray | None = None
    reference_actions: np.ndarray | None = None
    optimal: np.ndarray | None = None
    coverage = np.zeros(B)
    for b, ep in enumerate(episodes):
        n = int(lengths[b])
        infos = ep.get_infos()  # n + 1 infos for n steps
        after = infos[1:]
        reference = np.asarray(after[0][info_keys.REFERENCE], dtype=np.float64)
        k = np.minimum([info[info_keys.ELAPSED_STEPS] for info in after], len(reference) - 1)
        states[b, :n] = [info[info_keys.POSITION] for info in after]
        aligned[b, :n] = reference[k]
        taken = np.asarray(ep.get_actions())
        if actions is None:
            actions = np.zeros((B, T, *taken.shape[1:]), dtype=taken.dtype)
        actions[b, :n] = taken.reshape(n, *taken.shape[1:])
        if off_reference and discrete:
            masks = np.asarray([info[info_keys.OPTIMAL_ACTIONS] for info in infos[:-1]])
            if optimal is None:
                optimal = np.zeros((B, T, masks.shape[-1]), dtype=bool)
            optimal[b, :n] = masks
        elif off_reference:
            # a*_t of the state step t started from (info t), §VI.D continuous reading.
            ref_a = np.asarray([info[info_keys.REFERENCE_ACTION] for info in infos[:-1]])
            if reference_actions is None:
                reference_actions = np.zeros((B, T, *ref_a.shape[1:]))
            reference_actions[b, :n] = ref_a
        elif unused_mode == "coverage" and (ep.is_terminated or ep.is_truncated):
            # §III.D: counted once, at the episode's end, over the whole episode's actions.
            used = np.flatnonzero(after[-1][info_keys.ACTIONS_TAKEN])
            n_actions = len(after[-1][info_keys.ACTIONS_TAKEN])
            coverage[b] = penalties.unused_action_coverage(
                used[None], n_actions, c_unused=penalty["c_unused"]
            )[0]

    dev = penalties.deviation_per_step(
        states, aligned, norm=penalty["norm"], threshold=penalty["threshold"], mask=mask
    )
    unused = None
    if optimal is not None and actions is not None:
        unused = penalties.unused_action_off_reference_discrete(
            actions.astype(np.int64), optimal, c_unused=penalty["c_unused"], mask=mask
        )
    elif reference_actions is not None and actions is not None:
        unused = penalties.unused_action_off_reference_continuous(
            actions.astype(np.float64),
            reference_actions,
            c_unused=penalty["c_unused"],
            tol=penalty.get("action_tolerance", 0.1),
            mask=mask,
        )
    per_step = penalties.per_step_shares(
        dev,
        unused,
        coverage if unused_mode == "coverage" else None,
        is_reverse,
        mask,
        omega_dev=penalty["omega_dev"],
        omega_unused=penalty["omega_unused"],
        omega_f=penalty["omega_f"],
        omega_r=penalty["omega_r"],
        dev_reduce=penalty["reduce"],
    )
    dev_episode = penalties.episode_deviation(dev, reduce=penalty["reduce"], mask=mask)
    unused_episode = coverage + (unused.sum(axis=1) if unused is not None else 0.0)
    components = {
        metrics_keys.PENALTY_TOTAL: float(per_step.sum(axis=1).mean()),
        metrics_keys.PENALTY_UNUSED: float(np.mean(unused_episode)),
    }
    if (~is_reverse).any():
        components[metrics_keys.PENALTY_DEV_FORWARD] = float(dev_episode[~is_reverse].mean())
    if is_reverse.any():
        components[metrics_keys.PENALTY_DEV_REVERSE] = float(dev_episode[is_reverse].mean())
    return per_step, components
