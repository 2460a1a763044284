"""Episodes → Diffusion Policy's training windows (Chi et al. 2023; §VI.C). Ray-free.

A window is what one training sample of DP sees: the observation history ``[T_o, D]`` that
conditions the network and the action chunk ``[T_p, A]`` it denoises, cut from one episode of
``L`` steps (``obs[0 … L]``, ``actions[0 … L−1]``). As in Chi et al.'s and ManiSkill's datasets
the start s runs from ``−(T_o − 1)`` to ``L − T_p + T_a − 1``: the history before the first step
repeats ``obs[0]`` (and the chunk ``actions[0]``), and a chunk running past the end is padded --
for delta controllers (``*delta*`` control modes) with zero motion and the last gripper command,
otherwise with the last action. An episode shorter than the prediction horizon still gives its
windows (start 0 at least), padded the same way.

Each window carries the episode's self-imitation weight (docs/method.md, "Diffusion Policy":
``exp(−ρ · P_total / T)``, 1 with the penalty off) and, where the env reported them, the
reference actions a* of the chunk's steps for the auxiliary term (padded like the actions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from bidirpen_ray.config.schema import DiffusionPolicySettings

#: The window columns (also the Ray Data dataset's columns, under the module id).
OBS = "obs"
ACTIONS = "actions"
REFERENCE_ACTIONS = "reference_actions"
HAS_REFERENCE = "has_reference"
WEIGHTS = "weights"
IS_DEMO = "is_demo"
WINDOW_COLUMNS = (OBS, ACTIONS, REFERENCE_ACTIONS, HAS_REFERENCE, WEIGHTS, IS_DEMO)


@dataclass(frozen=True)
class Horizons:
    """Chi et al.'s three horizons: observations seen, actions executed, actions predicted.

    Built from ``algorithm.dp`` (:meth:`of`), whose schema checks them (each >= 1, and
    ``obs − 1 + action <= prediction``: the executed actions are
    ``chunk[obs − 1 : obs − 1 + action]``)."""

    obs: int
    action: int
    prediction: int

    @classmethod
    def of(cls, settings: DiffusionPolicySettings) -> Horizons:
        """T_o, T_a, T_p of ``algorithm.dp``."""
        return cls(settings.obs_horizon, settings.action_horizon, settings.prediction_horizon)


def episode_weight(step_penalties: NDArray[np.floating], rho: float) -> float:
    """``exp(−ρ · P_total / T)`` with ``P_total = Σ_t p_t`` over the episode's T steps."""
    steps = len(step_penalties)
    if steps == 0:
        return 1.0
    return math.exp(-rho * float(np.sum(step_penalties)) / steps)


def pad_action(last_action: NDArray[np.floating], control_mode: str | None) -> NDArray[np.float32]:
    """The action that pads a chunk past the episode's end (see the module docstring)."""
    pad = np.asarray(last_action, dtype=np.float32).copy()
    if control_mode is not None and "delta" in control_mode:
        pad[:-1] = 0.0  # no arm motion; the gripper keeps its last command
    return pad


def episode_windows(
    obs: NDArray[np.floating],
    actions: NDArray[np.floating],
    horizons: Horizons,
    *,
    weight: float = 1.0,
    reference_actions: NDArray[np.floating] | None = None,
    control_mode: str | None = None,
    is_demo: bool = False,
) -> dict[str, NDArray[np.generic]]:
    """Every training window of one episode (see the module docstring), as columns.

    Args:
        obs: ``[L + 1, D]`` or ``[L, D]`` (only the first L are conditioned on).
        actions: ``[L, A]``, L >= 1.
        horizons: T_o, T_a, T_p.
        weight: The episode's self-imitation weight.
        reference_actions: ``[L, A]`` a*_t, or None (no auxiliary term on these windows).
        control_mode: The controller (decides the padding action).
        is_demo: The episode is a demonstration (logged: the batch's demo share).
    """
    actions = np.asarray(actions, dtype=np.float32)
    length = len(actions)
    if length < 1:
        raise ValueError("an episode needs at least one action to give training windows")
    if len(obs) < length:
        raise ValueError(f"{len(obs)} observations for {length} actions")
    obs = np.asarray(obs, dtype=np.float32)[:length]
    starts = np.arange(-(horizons.obs - 1), max(length - horizons.prediction + horizons.action, 1))
    obs_index = np.clip(starts[:, None] + np.arange(horizons.obs)[None, :], 0, length - 1)
    act_index = starts[:, None] + np.arange(horizons.prediction)[None, :]
    past_end = act_index >= length
    act_index = np.clip(act_index, 0, length - 1)

    def chunk(values: NDArray[np.floating]) -> NDArray[np.float32]:
        out = np.asarray(values, dtype=np.float32)[act_index]
        out[past_end] = pad_action(values[-1], control_mode)
        return out

    n = len(starts)
    references = (
        chunk(reference_actions)
        if reference_actions is not None
        else np.zeros((n, horizons.prediction, actions.shape[1]), np.float32)
    )
    return {
        OBS: obs[obs_index],
        ACTIONS: chunk(actions),
        REFERENCE_ACTIONS: references,
        HAS_REFERENCE: np.full(n, reference_actions is not None, dtype=np.float32),
        WEIGHTS: np.full(n, weight, dtype=np.float32),
        IS_DEMO: np.full(n, is_demo, dtype=np.float32),
    }


def concat_windows(parts: list[dict[str, NDArray[np.generic]]]) -> dict[str, NDArray[np.generic]]:
    """The windows of several episodes as one set of columns."""
    if not parts:
        raise ValueError("no windows to concatenate")
    return {c: np.concatenate([p[c] for p in parts]) for c in WINDOW_COLUMNS}
