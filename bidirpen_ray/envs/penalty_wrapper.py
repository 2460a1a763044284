"""Per-step penalty shaping inside the env: r'_t = r_t − ρ · p_t (§III.B objective, §IV).

Computing the penalty where the step happens means every sampled transition already carries it:
on-policy batches and replayed n-step samples alike (DESIGN.md "RLlib": the off-policy placement).
The wrapper only gathers the step's state, action, direction and reference and calls the pure
functions of :mod:`bidirpen_ray.penalties`.

Contract with the wrapped env (the grid maze implements it; ManiSkill tasks get it from the
curriculum's reset wrapper and ``reference.py``): ``reset``/``step`` infos carry ``position``
(the deviation features φ(s)), ``is_reverse``, ``reference`` (τ* as ``[T* + 1, F]`` features from
this episode's start) and, for the off-reference term, ``optimal_actions`` (bool mask A*_t,
discrete actions) or ``reference_action`` (a*_t, continuous actions).
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from bidirpen_ray import penalties


class PenaltyRewardWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """Subtract ρ · p_t from every reward and report the components in ``info``.

    p_t is the step's share of P_total (DESIGN.md "The penalty, concretely"):
    ``p_t = ω_D · (ω_dev · d_t + ω_unused · u_t)`` with D the episode's direction,
    ``d_t = ||φ(s_{t+1}) − φ(s*_{t+1})||²`` (or L2, thresholded) against the time-aligned reference
    ``s*_k = τ*[min(k, T*)]``, and ``u_t`` the unused-action term:

    * ``off_reference``: ``C_unused · 1(a_t ∉ A*_t)`` at every step (§VI.D);
    * ``coverage``: ``C_unused · #(actions never taken)`` on the episode's last step (§III.D).

    With ``reduce: mean`` the deviation's episode value is a mean, which is only known at the end,
    so the whole mean lands on the last step (Σ_t p_t still equals P_total).

    Info keys added per step: ``raw_reward``, ``penalty_dev`` (d_t, or the mean on the last step),
    ``penalty_unused`` (u_t), ``penalty`` (p_t, weighted, before ρ).
    """

    def __init__(self, env: gym.Env[Any, Any], penalty: dict[str, Any]) -> None:
        super().__init__(env)
        self._discrete = isinstance(env.action_space, gym.spaces.Discrete)
        if not self._discrete and penalty["unused_mode"] == "coverage":
            raise ValueError(
                "penalty.unused_mode='coverage' needs a discrete action set (§III.D); use "
                "off_reference or none"
            )
        self._tol = float(penalty.get("action_tolerance", 0.1))
        self._weights = penalties.StepPenaltyWeights(
            omega_dev=penalty["omega_dev"],
            omega_unused=penalty["omega_unused"],
            omega_f=penalty["omega_f"],
            omega_r=penalty["omega_r"],
            c_unused=penalty["c_unused"],
        )
        self._rho = float(penalty["rho"])
        self._norm = penalty["norm"]
        self._threshold = penalty["threshold"]
        self._mean = penalty["reduce"] == "mean"
        self._unused_mode = penalty["unused_mode"]
        self._reference = np.zeros((1, 1))
        self._optimal_now = np.zeros(0, dtype=bool)
        self._is_reverse = False
        self._t = 0
        self._dev_sum = 0.0
        self._used: set[int] = set()

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._reference = np.asarray(info["reference"], dtype=np.float64)
        self._check_unused_inputs(info)
        self._optimal_now = np.asarray(
            info.get("optimal_actions", info.get("reference_action", ())),
            dtype=bool if self._discrete else np.float64,
        )
        self._is_reverse = bool(info["is_reverse"])
        self._t = 0
        self._dev_sum = 0.0
        self._used = set()
        return obs, info

    def _check_unused_inputs(self, info: dict[str, Any]) -> None:
        if self._unused_mode != "off_reference":
            return
        key = "optimal_actions" if self._discrete else "reference_action"
        if key not in info:
            raise ValueError(
                f"penalty.unused_mode='off_reference' needs the env to report {key!r}"
                + (
                    ""
                    if self._discrete
                    else " (demos recorded in the env's control mode); use penalty.unused_mode: "
                    "none or such demos"
                )
            )

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        done = terminated or truncated

        aligned = self._reference[min(self._t, len(self._reference) - 1)]
        dev = penalties.step_deviation(
            info["position"], aligned, norm=self._norm, threshold=self._threshold
        )
        self._dev_sum += dev
        if self._mean:
            # The episode mean is only known at the end, so all of it lands on the last step.
            dev = self._dev_sum / self._t if done else 0.0

        unused = 0.0
        if self._unused_mode == "off_reference" and self._discrete:
            unused = penalties.step_unused_off_reference(
                int(action), self._optimal_now, c_unused=self._weights.c_unused
            )
        elif self._unused_mode == "off_reference":
            # ||a_t − a*_t||_∞ > tol (§VI.D, continuous reading).
            off = np.max(np.abs(np.asarray(action, dtype=np.float64) - self._optimal_now))
            unused = self._weights.c_unused if off > self._tol else 0.0
        elif self._unused_mode == "coverage":
            self._used.add(int(action))
            if done:
                n_actions = int(self.action_space.n)  # type: ignore[attr-defined]
                unused = float(
                    penalties.unused_action_coverage(
                        np.array([sorted(self._used)]), n_actions, c_unused=self._weights.c_unused
                    )[0]
                )
        if self._unused_mode == "off_reference":
            self._optimal_now = np.asarray(
                info.get("optimal_actions", info.get("reference_action", ())),
                dtype=bool if self._discrete else np.float64,
            )

        p_t = penalties.step_penalty(
            dev, unused, is_reverse=self._is_reverse, weights=self._weights
        )
        info = dict(info)
        info.update(raw_reward=float(reward), penalty_dev=dev, penalty_unused=unused, penalty=p_t)
        # r'_t = r_t − ρ · p_t (§III.B), the single-step case of penalties.adjusted_rewards.
        return obs, float(reward) - self._rho * p_t, terminated, truncated, info
