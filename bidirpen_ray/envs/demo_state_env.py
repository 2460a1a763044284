"""What an env offers the reverse curriculum: resets to demonstration states (§III.C, RFCL).

Both task families implement :class:`DemoStateEnv` (structurally, no base class):
:class:`~bidirpen_ray.envs.grid_maze.GridMazeEnv` (a demo state is the agent's cell) and
:class:`~bidirpen_ray.envs.maniskill.ManiSkillEnv` (a demo state is ManiSkill's
``get_state_dict()``). :class:`~bidirpen_ray.curriculum.reset_wrapper.CurriculumResetWrapper`
needs nothing else from the env, so one wrapper and one
:class:`~bidirpen_ray.curriculum.reverse.ReverseCurriculum` give both families their reverse
starts, and λ (``curriculum.forward_fraction``) is applied in that wrapper only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Final, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

DEMO_STATE_OPTION: Final = "demo_state"
"""``reset(options={DEMO_STATE_OPTION: state})`` starts the episode in a recorded demo state.

The reset option form of :meth:`DemoStateEnv.reset_to_state`: the curriculum wrapper resets
through the whole wrapper chain (gymnasium's order and passive checkers included) with it.
"""


@runtime_checkable
class DemoStateEnv(Protocol):
    """An env that restores recorded demo states and reports their deviation features φ.

    Attributes:
        task_id: The task name the demos of this env are recorded under (the dataset's
            ``env_info.env_id``).
        control_mode: Name of the action set / controller the env's actions belong to; a demo
            whose ``control_mode`` differs has actions in another space.
    """

    task_id: str
    control_mode: str

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """gymnasium's reset; ``options[DEMO_STATE_OPTION]`` is :meth:`reset_to_state`."""
        ...

    def reset_to_state(self, seed: int, state: Mapping[str, Any]) -> tuple[Any, dict[str, Any]]:
        """Reset with ``seed`` (the demo's scene), then start the episode in ``state``.

        The episode is an ordinary forward one from there (same task, same dynamics, elapsed
        steps 0); the info follows :mod:`bidirpen_ray.info_keys` for that state.
        """
        ...

    def demo_features(self, seed: int, states: Sequence[Mapping[str, Any]]) -> NDArray[np.float64]:
        """φ(s) of each of ``states`` (one demo, reset seed ``seed``), ``float64[len(states), F]``.

        The same features the env reports as ``info["position"]``, so a demo's φ rows are the
        reference τ* the deviation term compares against.
        """
        ...
