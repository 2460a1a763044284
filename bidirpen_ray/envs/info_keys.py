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
#: step k (DESIGN.md: time-aligned reference).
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
