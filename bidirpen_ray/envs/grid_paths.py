"""Grid moves and BFS shortest paths: the dynamics and optimal references of the grid maze.

The eight moves of :class:`~bidirpen_ray.envs.grid_maze.GridMazeEnv` (§III.D), one deterministic
transition (:func:`next_cell`, forward by ``δ(a)``, ``reverse_step`` by ``-δ(a)``, §III.E), and the
BFS tables built on it: distances to a target, the optimal-action sets ``A*`` and the tie-broken
shortest paths ``τ*`` (§III.C–D). Cells are ``(row, col)``, 0-indexed, row 0 at the top. Layouts
come from :mod:`bidirpen_ray.envs.grid_layouts`.

Movement rules (shared by both directions, so the move graph is undirected and one BFS per target
serves both):

* moving into a wall or off the grid leaves the agent where it is;
* a diagonal move is refused (agent stays) when **both** orthogonal neighbours it passes between
  are walls, i.e. the agent may not squeeze through the corner of two diagonally touching walls.
  With one orthogonal neighbour free the diagonal move is allowed. Off-grid never counts here:
  if the diagonal target is on the grid so are both orthogonal neighbours. The rule is symmetric
  under inverting the move (the same two cells are passed), which keeps reverse dynamics the exact
  inverse of forward dynamics.
"""

from __future__ import annotations

import functools
import itertools
from collections import deque
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Final, Literal, NamedTuple, TypeAlias

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from bidirpen_ray.envs.grid_layouts import MazeLayout

Cell: TypeAlias = tuple[int, int]
"""A grid cell ``(row, col)``, 0-indexed, row 0 at the top."""

Direction: TypeAlias = Literal["forward", "reverse"]
"""Episode direction (§III.C): forward from the start, reverse from the goal."""

DIRECTIONS: Final[tuple[Direction, ...]] = ("forward", "reverse")

UNREACHABLE: Final = -1
"""Value of :func:`bfs_distances` at walls and at free cells not connected to the target."""


class Move(NamedTuple):
    """One of the eight grid moves (§III.D: "up, down, left, right, diagonal")."""

    name: str
    dr: int
    dc: int


MOVES: Final[tuple[Move, ...]] = (
    Move("up", -1, 0),
    Move("down", 1, 0),
    Move("left", 0, -1),
    Move("right", 0, 1),
    Move("up_left", -1, -1),
    Move("up_right", -1, 1),
    Move("down_left", 1, -1),
    Move("down_right", 1, 1),
)
"""Action ``i`` of ``Discrete(8)`` moves by ``(MOVES[i].dr, MOVES[i].dc)`` in a forward episode."""

NUM_ACTIONS: Final = len(MOVES)
ACTION_NAMES: Final[tuple[str, ...]] = tuple(m.name for m in MOVES)
ACTION_INDEX: Final[Mapping[str, int]] = {m.name: i for i, m in enumerate(MOVES)}
INVERSE_ACTION: Final[tuple[int, ...]] = tuple(
    next(j for j, n in enumerate(MOVES) if (n.dr, n.dc) == (-m.dr, -m.dc)) for m in MOVES
)
"""``INVERSE_ACTION[a]``: the action whose forward move is ``-δ(a)`` (``down_right → up_left``)."""


def as_cell(value: Any, what: str = "cell") -> Cell:
    """Coerce ``(r, c)`` given as tuple, list or array (YAML gives lists) to a ``Cell``."""
    try:
        row, col = value
        cell = (int(row), int(col))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{what} must be a pair (row, col) of integers, got {value!r}") from err
    if cell != (row, col):
        raise ValueError(f"{what} must hold integers, got {value!r}")
    return cell


def check_direction(direction: str) -> Direction:
    """``direction`` if it is one of ``DIRECTIONS``, else ``ValueError``."""
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {list(DIRECTIONS)}, got {direction!r}")
    return direction


def move_delta(action: int, direction: Direction) -> Cell:
    """The ``(dr, dc)`` that ``action`` moves by under ``direction``'s dynamics."""
    move = MOVES[action]
    # reverse_step (§III.E): the same action index moves by the inverted delta.
    sign = -1 if direction == "reverse" else 1
    return (sign * move.dr, sign * move.dc)


def apply_delta(layout: MazeLayout, cell: Cell, delta: Cell) -> Cell:
    """The cell reached from ``cell`` by ``delta``, or ``cell`` when the move is blocked."""
    target = (cell[0] + delta[0], cell[1] + delta[1])
    if not layout.is_free(target):
        return cell
    row_wall = (cell[0] + delta[0], cell[1]) in layout.walls
    col_wall = (cell[0], cell[1] + delta[1]) in layout.walls
    # Corner rule (module docstring): a diagonal may not pass between two walls.
    if delta[0] != 0 and delta[1] != 0 and row_wall and col_wall:
        return cell
    return target


def next_cell(
    layout: MazeLayout, cell: Sequence[int], action: int, direction: Direction = "forward"
) -> Cell:
    """One deterministic transition: the cell reached from ``cell`` by ``action``.

    Forward moves by ``δ(a)``; reverse (the paper's ``reverse_step``, §III.E) by ``-δ(a)``.
    Blocked moves (wall, off-grid, corner cut) leave the agent in place.

    Example:
        >>> from bidirpen_ray.envs.grid_layouts import LAYOUTS
        >>> open5 = LAYOUTS["open5"]
        >>> next_cell(open5, (2, 2), ACTION_INDEX["down_right"], "forward")
        (3, 3)
        >>> next_cell(open5, (2, 2), ACTION_INDEX["down_right"], "reverse")
        (1, 1)
    """
    if not 0 <= int(action) < NUM_ACTIONS:
        raise ValueError(f"action must be in [0, {NUM_ACTIONS}), got {action!r}")
    return apply_delta(layout, as_cell(cell), move_delta(int(action), check_direction(direction)))


@functools.lru_cache(maxsize=1024)
def _bfs_table(layout: MazeLayout, target: Cell) -> NDArray[np.int64]:
    dist = np.full(layout.shape, UNREACHABLE, dtype=np.int64)
    dist[target] = 0
    queue: deque[Cell] = deque([target])
    while queue:
        cell = queue.popleft()
        for move in MOVES:
            # The move graph is undirected (corner rule is symmetric), so distances *from* the
            # target equal distances *to* it, in either direction's dynamics.
            nxt = apply_delta(layout, cell, (move.dr, move.dc))
            if dist[nxt] == UNREACHABLE:
                dist[nxt] = dist[cell] + 1
                queue.append(nxt)
    # Cached and shared between callers: make accidental in-place edits fail loudly.
    dist.flags.writeable = False
    return dist


def bfs_distances(layout: MazeLayout, target: Sequence[int]) -> NDArray[np.int64]:
    """Shortest-path move counts to ``target`` from every cell, shape ``[H, W]``.

    Walls and cells not connected to ``target`` hold ``UNREACHABLE`` (-1). Distances are the same
    under forward and reverse dynamics (the move set is closed under inversion). Cached per
    ``(layout, target)``; the returned array is read-only.

    Raises:
        ValueError: ``target`` is a wall or off the grid.

    Example:
        >>> from bidirpen_ray.envs.grid_layouts import LAYOUTS
        >>> int(bfs_distances(LAYOUTS["open5"], (4, 4))[0, 0])
        4
    """
    cell = as_cell(target, "target")
    if not layout.is_free(cell):
        raise ValueError(f"target {cell} is a wall or off the grid of maze {layout.name!r}")
    return _bfs_table(layout, cell)


@functools.lru_cache(maxsize=1024)
def _action_mask_table(layout: MazeLayout, target: Cell, direction: Direction) -> NDArray[np.bool_]:
    dist = _bfs_table(layout, target)
    table = np.zeros((*layout.shape, NUM_ACTIONS), dtype=bool)
    for cell in layout.free_cells():
        d = dist[cell]
        if d <= 0:  # at the target or disconnected from it: no action is "optimal"
            continue
        for a in range(NUM_ACTIONS):
            nxt = apply_delta(layout, cell, move_delta(a, direction))
            table[cell][a] = dist[nxt] == d - 1
    table.flags.writeable = False
    return table


def optimal_action_mask(
    layout: MazeLayout, cell: Sequence[int], target: Sequence[int], direction: Direction
) -> NDArray[np.bool_]:
    """The set ``A*_t`` of optimal actions at ``cell`` as ``bool[8]`` (§VI.D ``a_t ∉ A*``).

    An action is optimal when its direction-adjusted move (``+δ(a)`` forward, ``-δ(a)`` reverse)
    reduces the BFS distance to ``target`` by exactly one. At the target itself, and at cells not
    connected to it, the mask is all ``False``: the episode is over there (or can never end), so
    there is no action to prefer; the unused-action penalty must not be charged on such steps.

    Example:
        >>> from bidirpen_ray.envs.grid_layouts import LAYOUTS
        >>> m = optimal_action_mask(LAYOUTS["open5"], (0, 0), (4, 4), "forward")
        >>> [ACTION_NAMES[a] for a in np.flatnonzero(m)]
        ['down_right']
    """
    c = as_cell(cell)
    t = as_cell(target, "target")
    if not layout.is_free(t):
        raise ValueError(f"target {t} is a wall or off the grid of maze {layout.name!r}")
    if not layout.in_bounds(c):
        raise ValueError(f"cell {c} is off the grid of maze {layout.name!r}")
    return _action_mask_table(layout, t, check_direction(direction))[c].copy()


@functools.lru_cache(maxsize=1024)
def _optimal_path(layout: MazeLayout, start: Cell, goal: Cell) -> tuple[Cell, ...]:
    dist = _bfs_table(layout, goal)
    if dist[start] == UNREACHABLE:
        raise ValueError(f"{goal} is not reachable from {start} in maze {layout.name!r}")
    mask = _action_mask_table(layout, goal, "forward")
    path = [start]
    cell = start
    while cell != goal:
        # Deterministic tie-break: the lowest action index among the optimal ones, i.e.
        # orthogonal moves before diagonal ones, in MOVES order.
        action = int(np.argmax(mask[cell]))
        cell = apply_delta(layout, cell, move_delta(action, "forward"))
        path.append(cell)
    return tuple(path)


def optimal_path(layout: MazeLayout, start: Sequence[int], goal: Sequence[int]) -> list[Cell]:
    """A shortest forward path ``[start, …, goal]`` (the reference ``τ*_F``, §III.C–D).

    Its length is ``bfs_distances(layout, goal)[start] + 1`` cells. Ties are broken by taking, at
    each cell, the optimal action with the lowest index in ``MOVES``, so the path is a pure
    function of its arguments.

    Raises:
        ValueError: ``start`` or ``goal`` is a wall/off-grid, or ``goal`` is unreachable.

    Example:
        >>> from bidirpen_ray.envs.grid_layouts import LAYOUTS
        >>> optimal_path(LAYOUTS["open5"], (0, 0), (4, 4))
        [(0, 0), (1, 1), (2, 2), (3, 3), (4, 4)]
    """
    s = as_cell(start, "start")
    g = as_cell(goal, "goal")
    for label, cell in (("start", s), ("goal", g)):
        if not layout.is_free(cell):
            raise ValueError(f"{label} {cell} is a wall or off the grid of maze {layout.name!r}")
    return list(_optimal_path(layout, s, g))


def path_actions(path: Sequence[Sequence[int]], direction: Direction) -> NDArray[np.int64]:
    """The actions that walk ``path`` cell by cell under ``direction``'s dynamics.

    Raises:
        ValueError: Two consecutive cells are not one move apart.
    """
    sign = -1 if check_direction(direction) == "reverse" else 1
    by_delta = {(sign * m.dr, sign * m.dc): i for i, m in enumerate(MOVES)}
    cells = [as_cell(p) for p in path]
    actions = []
    for a, b in itertools.pairwise(cells):
        delta = (b[0] - a[0], b[1] - a[1])
        if delta not in by_delta:
            raise ValueError(f"cells {a} and {b} are not one move apart")
        actions.append(by_delta[delta])
    return np.asarray(actions, dtype=np.int64)
