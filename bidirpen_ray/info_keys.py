"""The info-dict contract between envs and penalty code (wrappers, connectors, callbacks).

An env that supports penalties reports these keys in every ``reset``/``step`` info; names live
here once so the producer (the grid maze; ManiSkill via ``reference.py``) and every consumer agree.
"""

from __future__ import annotations

from typing import Final

#: φ(s) of the current state: the deviation features (grid: the cell, ``int64[2]``).
POSITION: Final = "position"
#: τ* of this episode as features, ``[T* + 1, F]`` as nested tuples (one object per episode;
#: not an array, so vector envs of references of different lengths pass it through).
REFERENCE: Final = "reference"
#: Steps taken so far in the episode; s*_k = REFERENCE[min(k, T*)] is aligned to the state after
#: step k (time-aligned reference: docs/method.md "Reference trajectories").
ELAPSED_STEPS: Final = "elapsed_steps"
#: A*_t: bool mask of the optimal actions at the current state (discrete action sets).
OPTIMAL_ACTIONS: Final = "optimal_actions"
#: bool mask of the actions taken so far in the episode (the `coverage` unused term, §III.D).
ACTIONS_TAKEN: Final = "actions_taken"
#: Direction of the episode (§III.C): True for a reverse episode.
IS_REVERSE: Final = "is_reverse"
#: Success flag of the current state (success-at-end is read from the last step).
SUCCESS: Final = "success"
#: a*_t: the reference action for the current state (continuous off-reference term, §VI.D);
#: present only where the demos were recorded in the env's control mode.
REFERENCE_ACTION: Final = "reference_action"
#: Demo the episode's reference comes from (-1 when there is none).
DEMO_ID: Final = "demo_id"
#: Demo state index the episode was reset to (0 for forward episodes).
START_INDEX: Final = "start_index"
#: Reset seed of the episode's initial scene.
RESET_SEED: Final = "reset_seed"
#: True on every step of a demonstration episode (RLPD's offline half, §VI.B); absent online.
IS_DEMO: Final = "is_demo"

# Reported by the grid maze only (bidirpen_ray.envs.grid_maze), for tests and inspection.
#: ``"forward"`` or ``"reverse"``: the episode's dynamics (§III.C ``reverse_step``).
DIRECTION: Final = "direction"
#: The cell the episode must reach, ``int64[2]``.
TARGET: Final = "target"
#: The cell the episode started in, ``int64[2]``.
EPISODE_START: Final = "episode_start"
#: BFS distance from the current cell to the target.
DISTANCE_TO_TARGET: Final = "distance_to_target"

# Read from ManiSkill's own info by the adapter (bidirpen_ray.envs.maniskill).
#: ManiSkill's success flag of the current state (a tensor there; :data:`SUCCESS` is its bool).
MANISKILL_SUCCESS: Final = "success"

# Written by the penalty wrapper (bidirpen_ray.envs.penalty_wrapper) into every step's info, read
# by the episode callback and, for replayed transitions, by the SAC-family learner connector.
#: r_t, the env's own reward before r'_t = r_t − ρ · p_t.
RAW_REWARD: Final = "raw_reward"
#: d_t, the step's deviation term (with ``reduce: mean``: 0, and the episode mean on the last step).
PENALTY_DEV: Final = "penalty_dev"
#: u_t, the step's unused-action term (``coverage``: the episode's count, on its last step).
PENALTY_UNUSED: Final = "penalty_unused"
#: p_t = ω_D · (ω_dev · d_t + ω_unused · u_t), the step's penalty before ρ.
STEP_PENALTY: Final = "penalty"
