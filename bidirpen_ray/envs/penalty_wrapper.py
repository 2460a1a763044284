"""Per-step penalty shaping inside the env: r'_t = r_t − ρ · p_t (§III.B objective, §IV).

Computing the penalty where the step happens means every sampled transition already carries it:
on-policy batches and replayed n-step samples alike (docs/method.md
"Where the penalty is computed"). Each step is the T = 1 case of :mod:`bidirpen_ray.penalty_inputs`,
the code the on-policy learner connector runs on whole episodes: the same inputs from the same
infos, the same checks, the equations of :mod:`bidirpen_ray.penalties`.

Contract with the wrapped env (the grid maze implements it; ManiSkill tasks get it from the
curriculum's reset wrapper and ``reference.py``): ``reset``/``step`` infos carry the keys of
:mod:`bidirpen_ray.info_keys` that :func:`~bidirpen_ray.penalty_inputs.check_infos` names.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from bidirpen_ray import info_keys, penalties, penalty_inputs
from bidirpen_ray.specs import PenaltySpec

#: ``env_config`` key of the :class:`~bidirpen_ray.specs.PenaltySpec` this wrapper applies
#: (``None``: no in-env penalty; set by ``bridge.env_config_for``).
PENALTY_KEY = "penalty"


class EpisodePenalty:
    """The penalty of one env's running episode, step by step (the T = 1 case of
    :mod:`~bidirpen_ray.penalty_inputs`): what :class:`PenaltyRewardWrapper` applies to one env
    and :class:`~bidirpen_ray.envs.batched.BatchedManiSkillEnv` to each of its sub-envs.

    Args:
        penalty: The experiment's :class:`~bidirpen_ray.specs.PenaltySpec`.
        discrete: Whether the action set is discrete (integer action ids).

    Raises:
        ValueError: ``penalty.unused_mode: coverage`` with continuous actions.
    """

    def __init__(self, penalty: PenaltySpec, *, discrete: bool) -> None:
        if not isinstance(penalty, PenaltySpec):
            raise TypeError(
                f"penalty must be a PenaltySpec (ExperimentConfig.penalty_spec()), got "
                f"{type(penalty).__name__}"
            )
        if not discrete and penalty.unused_mode == "coverage":
            raise ValueError(
                "penalty.unused_mode 'coverage' needs a discrete action set (§III.D); use "
                "off_reference or none"
            )
        self.penalty = penalty
        self.discrete = discrete
        self._reference = np.zeros((1, 1))
        self._last_info: Mapping[str, Any] = {}
        self._running = penalty_inputs.RunningDeviation()

    def begin(self, info: Mapping[str, Any]) -> None:
        """A new episode from the reset ``info`` (checked for what the penalty needs)."""
        penalty_inputs.check_infos(self.penalty, info, discrete=self.discrete)
        self._reference = penalty_inputs.reference_of(info)
        self._last_info = info
        self._running = penalty_inputs.RunningDeviation()

    def step(
        self, reward: float, action: Any, info: Mapping[str, Any], *, ends_episode: bool
    ) -> tuple[float, dict[str, Any]]:
        """``(r − ρ · p_t, info with the components)`` of the step that produced ``info``."""
        step = penalty_inputs.step_inputs(
            self.penalty,
            self._last_info,
            info,
            action,
            discrete=self.discrete,
            reference=self._reference,
            ends_episode=ends_episode,
        )
        share = penalty_inputs.step_share(self.penalty, step, self._running)
        self._last_info = info
        raw = float(reward)
        shaped_info = dict(info)
        shaped_info[info_keys.RAW_REWARD] = raw
        shaped_info[info_keys.PENALTY_DEV] = share.deviation
        shaped_info[info_keys.PENALTY_UNUSED] = share.unused
        shaped_info[info_keys.STEP_PENALTY] = share.penalty
        shaped = penalties.step_adjusted_reward(raw, share.penalty, rho=self.penalty.rho)
        return shaped, shaped_info


class PenaltyRewardWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """Subtract ρ · p_t from every reward and report the components in ``info``.

    p_t is the step's share of P_total (§III.B–C; docs/method.md
    "Per-step shares and the adjusted reward"):
    ``p_t = ω_D · (ω_dev · d_t + ω_unused · u_t)`` with D the episode's direction,
    ``d_t = ||φ(s_{t+1}) − φ(s*_{t+1})||²`` (or L2, thresholded) against the time-aligned reference
    ``s*_k = τ*[min(k, T*)]``, and ``u_t`` the unused-action term:

    * ``off_reference``: ``C_unused · 1(a_t ∉ A*_t)`` at every step (§VI.D);
    * ``coverage``: ``C_unused · #(actions never taken)`` on the episode's last step (§III.D).

    With ``reduce: mean`` the deviation's episode value is a mean, which is only known at the end,
    so the whole mean lands on the last step (Σ_t p_t still equals P_total).

    Info keys added per step (:mod:`~bidirpen_ray.info_keys`): ``RAW_REWARD``,
    ``PENALTY_DEV`` (d_t, or the mean on the last step), ``PENALTY_UNUSED`` (u_t),
    ``STEP_PENALTY`` (p_t, weighted, before ρ).

    Args:
        env: The task, reporting the penalty's infos.
        penalty: The experiment's :class:`~bidirpen_ray.specs.PenaltySpec`.

    Raises:
        ValueError: ``penalty.unused_mode: coverage`` with continuous actions (at construction),
            or a reset info without what the penalty needs (at reset).
    """

    def __init__(self, env: gym.Env[Any, Any], penalty: PenaltySpec) -> None:
        super().__init__(env)
        discrete = isinstance(env.action_space, gym.spaces.Discrete)
        self._episode = EpisodePenalty(penalty, discrete=discrete)
        self.penalty = penalty

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._episode.begin(info)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        shaped, info = self._episode.step(
            float(reward), action, info, ends_episode=terminated or truncated
        )
        return obs, shaped, terminated, truncated, info
