"""Grid maze with true reverse dynamics: the paper's running example (§III.A, §III.D, §III.E).

The paper motivates bidirectional learning with a maze explored "from both the start and finish
points" (§III.A, Fig. 5), works its penalty arithmetic on a 5x5 grid with eight moves (§III.D),
and its pseudo-code (§III.E) runs a second pass from ``environment.goal`` through
``environment.reverse_step(reverse_action)`` where the reverse action is "the inverse of forward
actions".

* **forward** episode: start at the task's ordinary initial state (the layout's ``S`` cell, or a
  seeded random free cell), target = goal ``G``; action ``a`` moves the agent by ``δ(a)``.
* **reverse starts in training** come from the curriculum wrapper, as on ManiSkill tasks
  (docs/method.md "Reverse episodes on the grid maze"): :meth:`GridMazeEnv.reset_to_state`
  starts an ordinary forward episode at a BFS demo's cell k near the goal, chosen by the RFCL
  reverse curriculum; the reference is the demo's suffix from k. The env implements
  :class:`~bidirpen_ray.envs.demo_state_env.DemoStateEnv` for that (a demo state is
  ``{"agent_cell": (row, col)}``, φ is the cell).
* **reverse_step** episode (the paper's §III.E pass, kept as an explicit env option,
  ``reverse_probability`` or ``options["direction"] = "reverse"``; training never sets it):
  start at the goal, target = that reset's forward start cell; action ``a`` moves the agent by
  ``-δ(a)``. Replaying a forward optimal action sequence backwards therefore walks the forward
  optimal path backwards.

Cells are ``(row, col)``, 0-indexed, row 0 at the top: the paper's 1-indexed ``(1,1) → (5,5)``
is ``(0,0) → (4,4)`` here. Every part of the step is deterministic; only resets draw from the
seeded RNG (the ``reverse_step`` direction with probability ``reverse_probability``, and optional
random starts).

Movement rules (walls, the grid edge, the corner rule) and the BFS references live in
:mod:`bidirpen_ray.envs.grid_paths`; the layouts in :mod:`bidirpen_ray.envs.grid_layouts`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Final, Literal, SupportsFloat, SupportsInt, TypeAlias

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bidirpen_ray import info_keys
from bidirpen_ray.envs.demo_state_env import DEMO_STATE_OPTION
from bidirpen_ray.envs.grid_layouts import FREE, GOAL, START, WALL, MazeLayout, resolve_layout
from bidirpen_ray.envs.grid_paths import (
    NUM_ACTIONS,
    UNREACHABLE,
    Cell,
    Direction,
    apply_delta,
    as_cell,
    bfs_distances,
    check_direction,
    move_delta,
    optimal_action_mask,
    optimal_path,
    path_actions,
)

logger = logging.getLogger(__name__)

CONTROL_MODE: Final = "grid_moves"
"""``control_mode`` of the grid's action set (the eight moves), as recorded in its demos."""
AGENT_CELL: Final = "agent_cell"
"""Key of the agent's cell in a grid env state (a demo's ``env_states``, ``int64[2]``)."""


# Observation layout. Exposed so penalty configs can name the deviation features φ(s) as an
# obs slice (§III.B) without hard-coding numbers.
OBS_ROW: Final = 0
OBS_COL: Final = 1
OBS_TARGET_ROW: Final = 2
OBS_TARGET_COL: Final = 3
OBS_DIRECTION: Final = 4
OBS_DIM: Final = 5
"""Length of the ``coordinates`` observation; ``onehot`` has ``2 * H * W + 1`` entries."""

ObservationMode: TypeAlias = Literal["coordinates", "onehot"]
OBSERVATION_MODES: Final[tuple[str, ...]] = ("coordinates", "onehot")
POSITION_SLICE: Final = slice(OBS_ROW, OBS_COL + 1)
"""Obs slice holding the normalized position, the φ(s) of the deviation penalty (§III.B)."""


def cell_features(layout: MazeLayout, cells: Any) -> NDArray[np.float32]:
    """Normalized ``(row/(H-1), col/(W-1))`` of ``cells`` (shape ``[..., 2]``), as in the obs.

    These are the deviation features φ(s) of §III.B: the deviation of a step is the distance
    between ``cell_features`` of the actual and the reference cell. A 1-wide axis maps to 0.
    """
    arr = np.asarray(cells, dtype=np.float64)
    if arr.shape[-1:] != (2,):
        raise ValueError(f"cells must have shape [..., 2], got {arr.shape}")
    # max(·, 1) keeps 1-row / 1-column mazes finite (their only coordinate is 0).
    scale = np.array([max(layout.height - 1, 1), max(layout.width - 1, 1)], dtype=np.float64)
    return (arr / scale).astype(np.float32)


class GridMazeEnv(gym.Env[NDArray[np.float32], np.int64]):
    """The paper's grid maze (§III.A, §III.D), with demo-state resets and ``reverse_step``.

    Observation ``Box(0, 1, (5,), float32)``:
    ``[row/(H-1), col/(W-1), target_row/(H-1), target_col/(W-1), direction]`` with direction 0
    for the ordinary dynamics, 1 for ``reverse_step`` ones; the policy is told because the same
    action moves the opposite way there. Action ``Discrete(8)``, see ``MOVES``.

    Reward: sparse, 1.0 on the step that reaches the target (``terminated=True``), else 0.0.
    ``truncated=True`` once ``max_episode_steps`` steps have passed without reaching the target.

    Resets: the *forward start* of a reset is ``options["start_cell"]``, else a random free cell
    at BFS distance ≥ ``min_start_distance`` from the goal when ``random_start`` (the ordinary
    initial distribution), else the layout's ``S``. A forward episode starts there with
    target = goal. Training's reverse starts (§III.C) are forward episodes started at a demo
    state by :meth:`reset_to_state` (the curriculum wrapper calls it). The ``reverse_step``
    option (§III.E) is separate: the direction comes from ``options["direction"]`` or, when
    absent, is ``"reverse"`` with probability ``reverse_probability`` (default 0) drawn from the
    env's seeded RNG; such an episode starts at the goal with target = that forward start, and
    every action moves by ``-δ(a)``.

    ``info`` (at reset and every step): ``direction`` (str), ``is_reverse`` (bool), ``position``
    and ``target`` and ``episode_start`` (``np.int64[2]``), ``optimal_actions`` (``bool[8]``,
    see :func:`optimal_action_mask`), ``success`` (bool), ``elapsed_steps`` (int),
    ``distance_to_target`` (int, BFS moves), ``reference`` (this episode's
    :meth:`reference_trajectory` as a tuple of ``T*+1`` cells, one shared object) and
    ``actions_taken`` (``bool[8]``, the moves used so far); key names in
    :mod:`bidirpen_ray.info_keys`.

    Args:
        layout: Preset name (``LAYOUTS``), ASCII rows or a ``MazeLayout``; default ``"open5"``.
            Mutually exclusive with ``size``.
        size: ``(H, W)`` for a layout given as ``walls``/``start``/``goal`` (see
            :meth:`MazeLayout.from_spec`).
        walls: Wall cells, with ``size``.
        start: Start cell, with ``size``; default ``(0, 0)``.
        goal: Goal cell, with ``size``; default ``(H-1, W-1)``.
        max_episode_steps: Truncation horizon; default ``4 * (H + W)``.
        random_start: Sample forward starts from the seeded RNG instead of using ``S``.
        min_start_distance: Minimum BFS distance to the goal of a random start (≥ 1).
        reverse_probability: Probability that a reset without an explicit direction is a
            ``reverse_step`` one (§III.E; an env option only, the curriculum never sets it).
        observation: ``"coordinates"`` (the 5 numbers above) or ``"onehot"``
            (``[one-hot(position) | one-hot(target) | direction]``, length ``2·H·W + 1``).
        render_mode: ``None`` or ``"ansi"``.
    """

    # Not ClassVar: gym.Env declares ``metadata`` as an instance attribute, and mypy rejects
    # overriding that with a class variable.
    metadata: dict[str, Any] = {"render_modes": ["ansi"], "render_fps": 4}  # noqa: RUF012

    def __init__(
        self,
        layout: MazeLayout | str | Sequence[str] | None = None,
        *,
        size: Sequence[int] | None = None,
        walls: Iterable[Sequence[int]] | None = None,
        start: Sequence[int] | None = None,
        goal: Sequence[int] | None = None,
        max_episode_steps: int | None = None,
        random_start: bool = False,
        min_start_distance: int = 1,
        reverse_probability: float = 0.0,
        observation: ObservationMode = "coordinates",
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if size is not None:
            if layout is not None:
                raise ValueError("give either `layout` or `size` (+ walls/start/goal), not both")
            self.layout = MazeLayout.from_spec(
                size, walls=walls or (), start=start if start is not None else (0, 0), goal=goal
            )
        else:
            if walls is not None or start is not None or goal is not None:
                raise ValueError("`walls`, `start` and `goal` need `size`; or edit the layout rows")
            self.layout = resolve_layout("open5" if layout is None else layout)

        height, width = self.layout.shape
        self.max_episode_steps = (
            4 * (height + width) if max_episode_steps is None else int(max_episode_steps)
        )
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be ≥ 1, got {max_episode_steps}")
        if int(min_start_distance) < 1:
            raise ValueError(f"min_start_distance must be ≥ 1, got {min_start_distance}")
        self.random_start = bool(random_start)
        self.min_start_distance = int(min_start_distance)
        self.reverse_probability = reverse_probability  # validated by the property setter
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode

        goal_dist = bfs_distances(self.layout, self.layout.goal)
        # Row-major order keeps random starts reproducible for a given seed.
        self._start_candidates: list[Cell] = [
            cell for cell in self.layout.free_cells() if goal_dist[cell] >= self.min_start_distance
        ]
        if self.random_start and not self._start_candidates:
            raise ValueError(
                f"no free cell of maze {self.layout.name!r} is at BFS distance ≥ "
                f"{self.min_start_distance} from the goal; lower min_start_distance"
            )

        if observation not in OBSERVATION_MODES:
            raise ValueError(
                f"observation must be one of {', '.join(OBSERVATION_MODES)}, got {observation!r}"
            )
        self.observation_mode: ObservationMode = observation
        obs_dim = OBS_DIM if observation == "coordinates" else 2 * height * width + 1
        self.observation_space = spaces.Box(0.0, 1.0, shape=(obs_dim,), dtype=np.float32)
        self.action_space = spaces.Discrete(NUM_ACTIONS)

        # Episode state; ``_position`` stays None until the first reset.
        self._direction: Direction = "forward"
        self._position: Cell | None = None
        self._episode_start: Cell = self.layout.start
        self._target: Cell = self.layout.goal
        self._forward_start: Cell = self.layout.start
        self._elapsed_steps = 0
        self._done = False
        self._reference_cache: tuple[tuple[int, ...], ...] = ()
        self._actions_taken: NDArray[np.bool_] = np.zeros(NUM_ACTIONS, dtype=bool)

    # -- configuration -------------------------------------------------------------------------

    @property
    def reverse_probability(self) -> float:
        """Probability that a reset without an explicit direction is a ``reverse_step`` one.

        An env option for the paper's §III.E pass; training's reverse starts (λ) come from the
        curriculum wrapper instead.
        """
        return self._reverse_probability

    @reverse_probability.setter
    def reverse_probability(self, value: SupportsFloat) -> None:
        lam = float(value)
        if not 0.0 <= lam <= 1.0:
            raise ValueError(f"reverse_probability must be in [0, 1], got {value}")
        self._reverse_probability = lam

    # -- gymnasium API -------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode; ``options`` may hold ``direction`` and ``start_cell``, or a demo state.

        ``start_cell`` is the *forward* start of the reset: where a forward episode begins, and
        the target of a ``reverse_step`` one (which begins at the goal). ``demo_state``
        (:data:`~bidirpen_ray.envs.demo_state_env.DEMO_STATE_OPTION`, a demo's
        ``{"agent_cell": (row, col)}``) starts a forward episode in that cell, the goal included:
        the reverse curriculum's start (§III.C), see :meth:`reset_to_state`.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        valid = {"direction", "start_cell", DEMO_STATE_OPTION}
        unknown = set(options) - valid
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; valid: {sorted(valid)}")
        if options.get(DEMO_STATE_OPTION) is not None:
            if options.get("direction") is not None or options.get("start_cell") is not None:
                raise ValueError("reset option demo_state excludes direction and start_cell")
            self._begin("forward", self._demo_cell(options[DEMO_STATE_OPTION]))
            return self._obs(), self._info()

        direction_opt = options.get("direction")
        if direction_opt is None:
            # Draw even when the probability is 0 or 1, so the rest of the reset consumes the RNG
            # identically whatever it is: changing it then changes only directions, not starts.
            u = float(self.np_random.random())
            direction: Direction = "reverse" if u < self._reverse_probability else "forward"
        else:
            direction = check_direction(direction_opt)

        if options.get("start_cell") is not None:
            forward_start = as_cell(options["start_cell"], "start_cell")
            if not self.layout.is_free(forward_start):
                raise ValueError(f"start_cell {forward_start} is a wall or off the grid")
            if bfs_distances(self.layout, self.layout.goal)[forward_start] <= 0:
                raise ValueError(
                    f"start_cell {forward_start} must differ from the goal and be connected to it"
                )
        elif self.random_start:
            idx = int(self.np_random.integers(len(self._start_candidates)))
            forward_start = self._start_candidates[idx]
        else:
            forward_start = self.layout.start
        self._begin(direction, forward_start)
        return self._obs(), self._info()

    def _begin(self, direction: Direction, forward_start: Cell) -> None:
        """Set up the episode state of a reset (forward start may be the goal: a demo's end)."""
        self._direction = direction
        self._forward_start = forward_start
        if direction == "forward":
            self._episode_start, self._target = forward_start, self.layout.goal
        else:
            self._episode_start, self._target = self.layout.goal, forward_start
        self._position = self._episode_start
        self._elapsed_steps = 0
        self._done = False
        logger.debug(
            "reset %s: %s episode %s -> %s",
            self.layout.name,
            direction,
            self._episode_start,
            self._target,
        )
        # τ* travels with every step's info (one shared array per episode), so learner-side
        # penalty code needs no env access, also for episode chunks that start mid-episode.
        # A tuple, not an array: gymnasium's vector envs stack array infos into one array per
        # key, which fails for references of different lengths; objects pass through as-is.
        self._reference_cache = tuple(map(tuple, self.reference_trajectory().tolist()))
        self._actions_taken = np.zeros(NUM_ACTIONS, dtype=bool)

    # -- demo states (DemoStateEnv, §III.C reverse curriculum) -----------------------------------

    @property
    def task_id(self) -> str:
        """The registered task name (``GridMaze-8x8-v0``), or ``GridMaze-<layout>`` when built
        directly; the ``env_info.env_id`` of this env's demos."""
        spec = self.spec
        return spec.id if spec is not None else f"GridMaze-{self.layout.name}"

    @property
    def control_mode(self) -> str:
        """:data:`CONTROL_MODE`: the eight moves of ``MOVES``, the action set of the demos."""
        return CONTROL_MODE

    def state_dict(self) -> dict[str, NDArray[np.int64]]:
        """The env state a demo records per step: ``{"agent_cell": int64[2]}``."""
        return {AGENT_CELL: np.asarray(self._require_position(), dtype=np.int64)}

    def reset_to_state(
        self, seed: int, state: Mapping[str, Any]
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset with ``seed``, then start a forward episode in the demo state's cell.

        The task is unchanged (target = goal, ordinary moves, elapsed steps 0); the reference is
        the BFS path from that cell, i.e. the BFS demo's suffix from it, and ``optimal_actions``
        is the BFS-optimal mask toward the goal. At the goal itself (a demo's final state) a
        move that stays there (into a wall or off the grid) succeeds at once.
        """
        return self.reset(seed=seed, options={DEMO_STATE_OPTION: state})

    def demo_features(self, seed: int, states: Sequence[Mapping[str, Any]]) -> NDArray[np.float64]:
        """φ of demo states: their cells as ``float64[K, 2]``, as ``info["position"]`` reports.

        ``seed`` is not needed on the grid (a cell is the whole state).
        """
        return np.asarray([self._demo_cell(s) for s in states], dtype=np.float64).reshape(-1, 2)

    def _demo_cell(self, state: Mapping[str, Any]) -> Cell:
        if not isinstance(state, Mapping) or AGENT_CELL not in state:
            raise ValueError(
                f"a grid demo state must be a mapping with {AGENT_CELL!r}, got {state!r}"
            )
        cell = as_cell(np.asarray(state[AGENT_CELL]).tolist(), AGENT_CELL)
        if not self.layout.is_free(cell):
            raise ValueError(
                f"demo state cell {cell} is a wall or off the grid of {self.layout.name!r}"
            )
        if bfs_distances(self.layout, self.layout.goal)[cell] == UNREACHABLE:
            raise ValueError(f"demo state cell {cell} is not connected to the goal")
        return cell

    def step(
        self, action: np.int64 | SupportsInt
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """Move by ``δ(a)`` (forward) or ``-δ(a)`` (reverse); reward 1.0 on reaching the target."""
        if self._position is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("episode is over (terminated or truncated); call reset()")
        a = int(action)
        if not self.action_space.contains(a):
            raise ValueError(f"action must be in [0, {NUM_ACTIONS}), got {action!r}")
        self._position = apply_delta(self.layout, self._position, move_delta(a, self._direction))
        self._actions_taken[a] = True
        self._elapsed_steps += 1
        terminated = self._position == self._target
        truncated = not terminated and self._elapsed_steps >= self.max_episode_steps
        self._done = terminated or truncated
        reward = 1.0 if terminated else 0.0
        return self._obs(), reward, terminated, truncated, self._info()

    def render(self) -> str | None:  # type: ignore[override]
        """Text picture (``render_mode="ansi"``): ``@`` agent, ``S`` forward start, ``G`` goal."""
        if self.render_mode != "ansi":
            return None
        grid = [[WALL if ch == WALL else FREE for ch in row] for row in self.layout.rows]
        grid[self._forward_start[0]][self._forward_start[1]] = START
        grid[self.layout.goal[0]][self.layout.goal[1]] = GOAL
        if self._position is not None:
            grid[self._position[0]][self._position[1]] = "@"
        header = (
            f"{self.layout.name} {self._direction} step {self._elapsed_steps}/"
            f"{self.max_episode_steps} target {self._target}"
        )
        return "\n".join([header, *("".join(row) for row in grid)]) + "\n"

    # -- reference trajectories (§III.C) ---------------------------------------------------------

    @property
    def direction(self) -> Direction:
        """Direction of the current episode."""
        return self._direction

    @property
    def position(self) -> Cell:
        """Current cell."""
        return self._require_position()

    @property
    def target(self) -> Cell:
        """Cell whose arrival ends the current episode with success."""
        return self._target

    @property
    def episode_start(self) -> Cell:
        """Cell where the current episode began (the goal in reverse)."""
        return self._episode_start

    def reference_trajectory(self) -> NDArray[np.int64]:
        """Cells of the current episode's optimal reference, shape ``[T*+1, 2]``.

        Forward: ``optimal_path(start, goal)`` = ``τ*_F``. Reverse: the same forward optimal path
        from this reset's forward start, reversed (goal → start) = ``τ*_R`` (§III.C); under
        reverse dynamics it is walked by the forward optimal actions in reverse order.
        """
        self._require_position()
        path = optimal_path(self.layout, self._forward_start, self.layout.goal)
        if self._direction == "reverse":
            path = path[::-1]
        return np.asarray(path, dtype=np.int64)

    def reference_actions(self) -> NDArray[np.int64]:
        """Actions ``a*_0 … a*_{T*-1}`` that walk :meth:`reference_trajectory` in this direction."""
        return path_actions(self.reference_trajectory().tolist(), self._direction)

    def reference_features(self, cells: Any) -> NDArray[np.float32]:
        """Deviation features φ of ``cells`` (``[..., 2]``): the obs's normalized (row, col)."""
        return cell_features(self.layout, cells)

    def position_features(self) -> NDArray[np.float32]:
        """φ(s_t) of the current cell, equal to ``obs[POSITION_SLICE]``."""
        return cell_features(self.layout, self._require_position())

    # -- internals -----------------------------------------------------------------------------

    def _require_position(self) -> Cell:
        if self._position is None:
            raise RuntimeError("call reset() first")
        return self._position

    def _obs(self) -> NDArray[np.float32]:
        position = self._require_position()
        if self.observation_mode == "onehot":
            return self._onehot_obs(position)
        obs = np.empty(OBS_DIM, dtype=np.float32)
        obs[POSITION_SLICE] = cell_features(self.layout, position)
        obs[OBS_TARGET_ROW : OBS_TARGET_COL + 1] = cell_features(self.layout, self._target)
        obs[OBS_DIRECTION] = 1.0 if self._direction == "reverse" else 0.0
        return obs

    def _onehot_obs(self, position: Cell) -> NDArray[np.float32]:
        # [one-hot(position) | one-hot(target) | direction]: a tabular encoding that a small MLP
        # learns in a few thousand steps, where normalized coordinates need a far larger budget.
        height, width = self.layout.shape
        cells = height * width
        obs = np.zeros(2 * cells + 1, dtype=np.float32)
        obs[position[0] * width + position[1]] = 1.0
        obs[cells + self._target[0] * width + self._target[1]] = 1.0
        obs[-1] = 1.0 if self._direction == "reverse" else 0.0
        return obs

    def _info(self) -> dict[str, Any]:
        position = self._require_position()
        return {
            info_keys.DIRECTION: self._direction,
            info_keys.IS_REVERSE: self._direction == "reverse",
            info_keys.POSITION: np.asarray(position, dtype=np.int64),
            info_keys.TARGET: np.asarray(self._target, dtype=np.int64),
            info_keys.EPISODE_START: np.asarray(self._episode_start, dtype=np.int64),
            info_keys.OPTIMAL_ACTIONS: optimal_action_mask(
                self.layout, position, self._target, self._direction
            ),
            info_keys.SUCCESS: position == self._target,
            info_keys.ELAPSED_STEPS: self._elapsed_steps,
            info_keys.DISTANCE_TO_TARGET: int(bfs_distances(self.layout, self._target)[position]),
            info_keys.REFERENCE: self._reference_cache,
            info_keys.ACTIONS_TAKEN: self._actions_taken.copy(),
        }
