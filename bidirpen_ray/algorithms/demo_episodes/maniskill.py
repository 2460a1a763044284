"""ManiSkill demonstrations as offline episodes: continuous actions, the env's reward (§VI.B).

RLPD's offline half (Ball et al. 2023; the RFCL recipe, docs/method.md "RLPD") on a ManiSkill task
(PickCube-v1, PushCube-v1, StackCube-v1, PegInsertionSide-v1, ... ; state observations). Each
demo of the experiment's dataset (:class:`~bidirpen_ray.demos.maniskill_format.DemoDataset`, e.g.
from ``bidirpen demos generate --control-mode pd_joint_delta_pos``) becomes one finished
:class:`SingleAgentEpisode` holding what the training env
(:class:`~bidirpen_ray.envs.maniskill.ManiSkillEnv` under the curriculum and penalty wrappers)
would have recorded had its policy played the demo's actions from the demo's reset seed:

* **Observations** are the file's ``obs [T + 1, D]``: ManiSkill's ``RecordEpisode`` writes the
  flattened ``state`` observation the env returns (``float32``, same order), with one
  exception, ``obs[0]``, which is replaced by the training env's reset observation for the
  demo's seed. ManiSkill's CPU simulator carries contact state across resets, and
  contact-derived entries (PickCube's ``is_grasped``) are computed from the last simulation
  step's contacts: a file's ``obs[0]`` of every demo after the first carries the previous
  demo's final contact flag (measured: PickCube's ``is_grasped`` = 1 at reset). The reset
  observations here are read before the env takes any step, so they describe the state
  itself. Every later observation is the env's own when the demos are replayed in file order
  from a fresh env (the recording's history: measured max abs difference 0 to 2.2e-7 on 10
  PickCube-v1 and 10 PushCube-v1 demos); a demo replayed after another history drifts once
  contacts begin (up to 0.008 on PickCube, 0.18 on PushCube), the simulator's own history
  dependence, not a conversion error: each recorded step is a transition of the env. The
  demo's first step is checked (its action replayed from the reset, the observation compared
  with ``obs[1]`` to 1e-5), so a file recorded with other env settings is refused
  (:class:`DemoFileError`) rather than trained on.
* **Actions** must belong to the training env's controller (``trajectories' control_mode``, the
  env's ``control_mode``) and lie inside its action Box; otherwise :class:`DemoFileError` names
  the file, both controllers and the conversion command.
* **Rewards** are relabelled with the training env's reward. ``reward_mode: sparse`` (RLPD's):
  exactly as ``ManiSkillEnv.step`` computes it, r_t = 1.0 if ``success`` after step t, else
  0.0 (the file's ``success [T]``). ``reward_mode: dense`` (TD-MPC2's PushCube config): the
  env's own dense reward of each transition, evaluated on the recorded next state
  (:meth:`~bidirpen_ray.envs.maniskill.ManiSkillEnv.demo_rewards`), so demo and online rewards
  share one scale. Where the episode ends comes from the file in both modes. When the env
  terminates on success
  (``env.terminate_on_success``, the default; and on ManiSkill's own termination, the file's
  ``terminated [T]``) the episode is **cut after the first such step** and ends terminated; a
  motion-planning demo that keeps moving after success loses those steps (measured on 10 demos
  each: PushCube 6–10 steps, PickCube 3–7; PickCube's seed 8 succeeds after its first step, so
  it keeps one). With ``terminate_on_success: false`` the whole demo is kept and ends truncated
  (sparse: rewards 1.0 on every step after which it is at the goal). A demo that never
  succeeds ends truncated with rewards 0 (sparse). The demo is not cut at the env's time limit
  (PickCube's 50 steps; the plans take ~74): a time limit only truncates, and SAC and TD-MPC2
  bootstrap through a truncation, so every demo transition is a valid target.
* **Infos** follow the info contract (:mod:`bidirpen_ray.info_keys`) of a forward episode of
  the curriculum wrapper from the demo's seed: ``position`` φ(s_k), ``reference`` τ* (the whole
  demo's φ rows: the demo is its own reference), ``reference_action`` a*_k (the demo's own
  action, its last repeated past the end, as :meth:`~bidirpen_ray.reference.
  ReferenceTrajectory.aligned_actions`), ``elapsed_steps`` k, ``is_reverse`` False,
  ``success``, ``demo_id`` / ``start_index`` 0 / ``reset_seed``, and ``is_demo`` True. φ of a
  ManiSkill state is read from the simulator (TCP and object poses), so one env is built on
  the driver from the trial's ``env_config`` (:func:`~bidirpen_ray.envs.registry.env_creator`),
  asked for :meth:`~bidirpen_ray.envs.maniskill.ManiSkillEnv.demo_features` of every demo, and
  closed. Measured on a 2-core CPU for 10 demos: the build takes 0.75–1.1 s once ManiSkill is
  imported (8–9 s as the process's first, importing ManiSkill), then 0.1–0.3 s per demo (three
  resets, one step, T + 1 state restores).

Rewards are then shaped by the one penalty path (:func:`~bidirpen_ray.algorithms.demo_episodes.
shaping.shaped_episode`, i.e. :func:`~bidirpen_ray.connectors.penalty_reward_shaping.
episode_penalties`), so a demo costs nothing under ``off_reference`` (φ(s_k) = τ*[k] and
a_k = a*_k); ``coverage`` needs a discrete action set and is refused by that path.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from bidirpen_ray import info_keys
from bidirpen_ray.algorithms.demo_episodes.shaping import first_demos, shaped_episode
from bidirpen_ray.demos.maniskill_format import DemoDataset, DemoFileError, DemoTrajectory
from bidirpen_ray.envs.registry import ENV_CONFIG_NAME_KEY, env_creator
from bidirpen_ray.specs import PenaltySpec

logger = logging.getLogger(__name__)

#: RLPD's reward (the RFCL recipe): the success flag of each step.
SPARSE_REWARD_MODE = "sparse"
#: The training env's reward modes the demos can be relabelled with.
RELABEL_REWARD_MODES = (SPARSE_REWARD_MODE, "dense")
#: Largest |env obs − recorded obs[1]| accepted after a demo's first action (float32 round trip).
FIRST_STEP_ATOL = 1e-5


def _where(demos: DemoDataset, traj: DemoTrajectory) -> str:
    return f"{demos.h5_path}: traj_{traj.episode_id}"


def check_controller(
    demos: DemoDataset, trajectories: Sequence[DemoTrajectory], control_mode: str
) -> None:
    """:class:`DemoFileError` unless every trajectory's actions belong to ``control_mode``.

    The message names the file, both controllers and the two commands that convert the demos.
    """
    wrong = [t for t in trajectories if t.control_mode != control_mode]
    if wrong:
        modes = sorted({t.control_mode for t in wrong})
        raise DemoFileError(
            f"{demos.json_path}: episodes {[t.episode_id for t in wrong]} use control_mode "
            f"{', '.join(map(repr, modes))}, but the training env's controller is "
            f"{control_mode!r} (env.control_mode); RLPD replays demo actions as they are, so "
            f"convert them with `python -m mani_skill.trajectory.replay_trajectory --traj-path "
            f"{demos.h5_path} -c {control_mode} -o state --save-traj` (or `bidirpen demos "
            f"generate --control-mode {control_mode}`)"
        )


def check_spaces(
    demos: DemoDataset,
    trajectories: Sequence[DemoTrajectory],
    observation_space: gym.spaces.Box,
    action_space: gym.spaces.Box,
) -> None:
    """:class:`DemoFileError` unless each trajectory has ``obs`` and ``success`` of the env's
    shapes and actions of the Box's shape inside its bounds (message: file, field, shapes)."""
    obs_shape = tuple(observation_space.shape or ())
    act_shape = tuple(action_space.shape or ())
    low = np.broadcast_to(np.asarray(action_space.low, dtype=np.float32), act_shape)
    high = np.broadcast_to(np.asarray(action_space.high, dtype=np.float32), act_shape)
    for traj in trajectories:
        where = _where(demos, traj)
        if traj.obs is None:
            raise DemoFileError(
                f"{where}/obs is missing: RLPD needs the recorded state observations (record "
                "or convert the demos with obs_mode 'state')"
            )
        if tuple(traj.obs.shape[1:]) != obs_shape:
            raise DemoFileError(
                f"{where}/obs holds observations of shape {tuple(traj.obs.shape[1:])}, the "
                f"training env's observation space has shape {obs_shape}"
            )
        if traj.success is None:
            raise DemoFileError(
                f"{where}/success is missing: it is needed to relabel the sparse reward"
            )
        if tuple(traj.actions.shape[1:]) != act_shape:
            raise DemoFileError(
                f"{where}/actions holds actions of shape {tuple(traj.actions.shape[1:])}, the "
                f"training env's action space has shape {act_shape}"
            )
        outside = (traj.actions < low) | (traj.actions > high)
        if outside.any():
            t, i = (int(v) for v in np.argwhere(outside)[0])
            raise DemoFileError(
                f"{where}/actions[{t}, {i}] = {float(traj.actions[t, i])} lies outside the "
                f"training env's action space [{float(low[i])}, {float(high[i])}] "
                f"({int(outside.any(axis=1).sum())} of {traj.length} actions are outside)"
            )


def sparse_episode_end(traj: DemoTrajectory) -> tuple[int, bool]:
    """``(T', terminated)``: the env's episode ends after step T' − 1, the first step whose
    ``success`` (or ManiSkill's own ``terminated``) is set; ``(T, False)`` when none is."""
    assert traj.success is not None
    ends = np.asarray(traj.success, dtype=bool)
    if traj.terminated is not None:
        ends = ends | np.asarray(traj.terminated, dtype=bool)
    hits = np.flatnonzero(ends)
    if hits.size == 0:
        return traj.length, False
    return int(hits[0]) + 1, True


def episode_end(traj: DemoTrajectory, terminate_on_success: bool = True) -> tuple[int, bool]:
    """``(T', terminated)`` of the training env's episode along ``traj``:
    :func:`sparse_episode_end` when the env terminates on success, else the whole demo,
    truncated (the file's ``terminated`` also marks success, and motion-planning demos do not
    fail)."""
    return sparse_episode_end(traj) if terminate_on_success else (traj.length, False)


def sparse_rewards(traj: DemoTrajectory, length: int) -> np.ndarray:
    """r_t = 1.0 where ``success`` after step t, else 0.0, for t < ``length`` (``float64``):
    ``ManiSkillEnv.step`` with ``reward_mode: sparse``."""
    assert traj.success is not None
    return np.asarray(traj.success[:length], dtype=np.float64)


def maniskill_demo_infos(
    traj: DemoTrajectory, features: np.ndarray, length: int, demo_id: int
) -> list[dict[str, Any]]:
    """The ``length + 1`` infos of the demo's first ``length`` steps (reset info first).

    Args:
        traj: The demo.
        features: φ(s_k) of every state of the whole demo, ``[T + 1, F]`` (its τ*).
        length: T', the steps kept (:func:`sparse_episode_end`).
        demo_id: The demo's index in its file (the curriculum wrapper's ``demo_id``).
    """
    assert traj.success is not None
    reference = tuple(map(tuple, np.asarray(features, dtype=np.float64).tolist()))
    infos = []
    for k in range(length + 1):
        infos.append(
            {
                info_keys.POSITION: np.asarray(features[k], dtype=np.float64),
                info_keys.REFERENCE: reference,
                info_keys.REFERENCE_ACTION: traj.actions[min(k, traj.length - 1)],
                info_keys.ELAPSED_STEPS: k,
                info_keys.IS_REVERSE: False,
                info_keys.SUCCESS: bool(k > 0 and traj.success[k - 1]),
                info_keys.DEMO_ID: demo_id,
                info_keys.START_INDEX: 0,
                info_keys.RESET_SEED: traj.seed,
                info_keys.IS_DEMO: True,
            }
        )
    return infos


def maniskill_demo_episode(
    traj: DemoTrajectory,
    features: np.ndarray,
    penalty: PenaltySpec | None,
    observation_space: gym.spaces.Box,
    action_space: gym.spaces.Box,
    *,
    demo_id: int = 0,
    reset_obs: np.ndarray | None = None,
    terminate_on_success: bool = True,
    env_rewards: np.ndarray | None = None,
) -> SingleAgentEpisode:
    """One finished episode of ``traj``: cut at its first success (where the env ends on
    success), rewards shaped by ``penalty`` (None: left as relabelled); see the module
    docstring.

    Args:
        traj: A demo that passed :func:`check_spaces` and :func:`check_controller`.
        features: φ(s_k) of all ``T + 1`` states of ``traj`` (``ManiSkillEnv.demo_features``).
        penalty: The experiment's penalty, or None.
        observation_space / action_space: The training env's spaces.
        demo_id: The demo's index in its file.
        reset_obs: The env's reset observation for the demo's seed, used as its first
            observation (None: the recorded ``obs[0]``).
        terminate_on_success: The training env's ``terminate_on_success``.
        env_rewards: The env's own reward of each of the demo's transitions, ``[T]`` (dense
            reward); None: the sparse reward from the file's ``success``.

    Raises:
        DemoFileError: ``features`` does not have one row per state, or ``reset_obs`` has
            another shape than the observations.
        ValueError: ``penalty`` needs what a continuous episode cannot report (``coverage``).
    """
    assert traj.obs is not None
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or features.shape[0] != traj.length + 1:
        raise DemoFileError(
            f"trajectory {traj.episode_id}: φ(s) of {features.shape[0]} states given, the demo "
            f"has {traj.length + 1}"
        )
    length, terminated = episode_end(traj, terminate_on_success)
    if env_rewards is None:
        rewards = sparse_rewards(traj, length)
    else:
        rewards = np.asarray(env_rewards[:length], dtype=np.float64)
    observations = np.array(traj.obs[: length + 1], dtype=np.float32)
    if reset_obs is not None:
        if np.shape(reset_obs) != observations.shape[1:]:
            raise DemoFileError(
                f"trajectory {traj.episode_id}: reset observation of shape "
                f"{np.shape(reset_obs)}, the demo's are {observations.shape[1:]}"
            )
        observations[0] = reset_obs
    if not terminated and not traj.succeeded:
        logger.warning(
            "RLPD demo %d (seed %d) never succeeds: kept as a truncated episode",
            traj.episode_id,
            traj.seed,
        )
    return shaped_episode(
        list(observations),
        maniskill_demo_infos(traj, features, length, demo_id),
        list(np.asarray(traj.actions[:length], dtype=np.float32)),
        rewards,
        penalty,
        observation_space,
        action_space,
        terminated=terminated,
        truncated=not terminated,
    )


@dataclass(frozen=True)
class EnvReadings:
    """What the training env says about the demos (:func:`read_from_env`).

    Attributes:
        reset_obs: Per demo, the env's reset observation for its seed, ``float32[D]``.
        features: Per demo, φ(s_k) of its ``T + 1`` states, ``float64[T + 1, F]``.
        first_step_error: Per demo, max |env obs − recorded obs[1]| after its first action.
        rewards: Per demo, the env's reward of each transition ``[T]``, or None when not read
            (the sparse reward comes from the file).
    """

    reset_obs: list[np.ndarray]
    features: list[np.ndarray]
    first_step_error: list[float]
    rewards: list[np.ndarray] | None = None


def read_from_env(
    env: Any,
    demos: DemoDataset,
    trajectories: Sequence[DemoTrajectory],
    *,
    rewards: bool = False,
) -> EnvReadings:
    """Reset observations, φ(s) and a first-step check of every trajectory, from ``env``.

    ``env`` is the training env (a :class:`~bidirpen_ray.envs.demo_state_env.DemoStateEnv`
    that has not stepped yet). All resets come before any step, so no reset observation
    carries contacts of a step (ManiSkill computes contact-derived entries, PickCube's
    ``is_grasped``, from the last simulation step). Then each demo's first action is replayed
    from its reset and the observation compared with the recorded ``obs[1]``; the first step of a
    motion-planning demo touches nothing, so it is exact in the recording's env (measured 0.0).
    With ``rewards`` the env's own reward of every transition is read last
    (:meth:`~bidirpen_ray.envs.maniskill.ManiSkillEnv.demo_rewards`).

    Raises:
        DemoFileError: A first step that does not reproduce the recorded observation (the demos
            were recorded with other env settings).
    """
    base = env.unwrapped
    reset_obs = [
        np.asarray(env.reset(seed=traj.seed)[0], dtype=np.float32) for traj in trajectories
    ]
    features = [
        np.asarray(base.demo_features(traj.seed, traj.states()), dtype=np.float64)
        for traj in trajectories
    ]
    errors = []
    for traj in trajectories:
        assert traj.obs is not None
        env.reset(seed=traj.seed)
        obs = np.asarray(env.step(traj.actions[0])[0], dtype=np.float64)
        error = float(np.max(np.abs(obs - traj.obs[1])))
        if not error <= FIRST_STEP_ATOL:
            raise DemoFileError(
                f"{_where(demos, traj)}/obs[1] is not what the training env returns after the "
                f"demo's first action from seed {traj.seed} (max abs difference {error:.3g} > "
                f"{FIRST_STEP_ATOL}): the demos were recorded with other env settings "
                f"(env_info.env_kwargs {dict(demos.env_kwargs)}); record them for the training "
                "env"
            )
        errors.append(error)
    env_rewards = None
    if rewards:
        env_rewards = [
            base.demo_rewards(traj.seed, traj.states(), traj.actions) for traj in trajectories
        ]
    return EnvReadings(reset_obs, features, errors, env_rewards)


def maniskill_episodes_for(
    demos: DemoDataset,
    num_demos: int,
    penalty: PenaltySpec | None,
    observation_space: gym.Space[Any],
    action_space: gym.Space[Any],
    *,
    env_config: Mapping[str, Any],
) -> list[SingleAgentEpisode]:
    """The first ``num_demos`` ManiSkill demos as finished episodes for the env of
    ``env_config`` (:func:`maniskill_demo_episode` each; see the module docstring).

    Args:
        demos: The experiment's demo dataset.
        num_demos: How many of its demos (``env.num_demos``).
        penalty: The experiment's penalty, or None (rewards left as relabelled).
        observation_space / action_space: The RL module's spaces (Box, Box).
        env_config: The trial's RLlib ``env_config`` (``{"name", "env_kwargs", ...}``); one env
            is built from it (:func:`~bidirpen_ray.envs.registry.env_creator`, no wrappers)
            to read φ(s) and check the observations, then closed.

    Raises:
        DemoFileError: Too few demos; demos of another task or controller; observations,
            actions or success flags that do not fit the env (see :func:`check_spaces`).
        ValueError: Spaces that are not Boxes, or a training env whose reward mode is neither
            sparse nor dense.
    """
    if not isinstance(action_space, gym.spaces.Box) or not isinstance(
        observation_space, gym.spaces.Box
    ):
        raise DemoFileError(
            f"{demos.h5_path}: RLPD's {demos.env_id} demos need Box observation and action "
            f"spaces, got {observation_space} and {action_space}"
        )
    task = env_config.get(ENV_CONFIG_NAME_KEY)
    if task != demos.env_id:
        raise DemoFileError(
            f"{demos.json_path}: env_info.env_id is {demos.env_id!r}, but the training env is "
            f"{task!r}"
        )
    trajectories = first_demos(demos, num_demos)
    tick = time.perf_counter()
    env = env_creator(env_config)
    built = time.perf_counter() - tick
    try:
        base: Any = env.unwrapped
        check_controller(demos, trajectories, str(base.control_mode))
        reward_mode = getattr(base, "reward_mode", None)
        if reward_mode not in RELABEL_REWARD_MODES:
            raise ValueError(
                f"the demos are relabelled with the training env's reward, but its "
                f"env.reward_mode {reward_mode!r} is not one of {RELABEL_REWARD_MODES}"
            )
        terminate_on_success = bool(getattr(base, "terminate_on_success", True))
        # After the controller: actions of another controller are also outside the Box.
        check_spaces(demos, trajectories, observation_space, action_space)
        readings = read_from_env(
            env, demos, trajectories, rewards=reward_mode != SPARSE_REWARD_MODE
        )
    finally:
        env.close()
    logger.info(
        "RLPD demos of %s: env built in %.2fs, %d demos read in %.2fs (first-step obs error "
        "max %.3g)",
        demos.env_id,
        built,
        len(trajectories),
        time.perf_counter() - tick - built,
        max(readings.first_step_error),
    )
    return [
        maniskill_demo_episode(
            traj,
            readings.features[i],
            penalty,
            observation_space,
            action_space,
            demo_id=i,
            reset_obs=readings.reset_obs[i],
            terminate_on_success=terminate_on_success,
            env_rewards=None if readings.rewards is None else readings.rewards[i],
        )
        for i, traj in enumerate(trajectories)
    ]
