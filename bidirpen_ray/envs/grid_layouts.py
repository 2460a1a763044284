"""Maze layouts of the grid maze: :class:`MazeLayout` (parsed ASCII rows) and the presets.

``'#'`` wall, ``'.'`` free, ``'S'`` start, ``'G'`` goal. A layout is validated on construction,
the goal's reachability from the start under the movement rules of
:mod:`bidirpen_ray.envs.grid_paths` included. ``LAYOUTS`` holds the presets that the registry's
``GridMaze-*`` ids name; :func:`resolve_layout` turns a name, rows or a layout into a layout.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Final

from bidirpen_ray.envs.grid_paths import UNREACHABLE, Cell, as_cell, bfs_distances

WALL: Final = "#"
FREE: Final = "."
START: Final = "S"
GOAL: Final = "G"
_LAYOUT_CHARS: Final = frozenset({WALL, FREE, START, GOAL})


@dataclass(frozen=True)
class MazeLayout:
    """A parsed, validated maze given as ASCII rows.

    Characters: ``'#'`` wall, ``'.'`` free, ``'S'`` start (free), ``'G'`` goal (free). Rows must
    be non-empty and of equal width; exactly one ``S`` and one ``G``; ``G`` must be reachable from
    ``S`` under the movement rules of :mod:`~bidirpen_ray.envs.grid_paths`. Otherwise
    ``ValueError`` names the problem.

    Equality and hashing use ``rows`` only, so equal mazes share the BFS caches of
    :mod:`~bidirpen_ray.envs.grid_paths`.

    Attributes:
        rows: The ASCII rows, top row first.
        name: Label used in messages and ``repr``; not part of equality.
        height: Number of rows ``H``.
        width: Number of columns ``W``.
        start: The ``S`` cell.
        goal: The ``G`` cell.
        walls: The ``'#'`` cells.

    Example:
        >>> layout = MazeLayout(("S.#", "..G"))
        >>> layout.start, layout.goal, layout.height, layout.width
        ((0, 0), (1, 2), 2, 3)
    """

    rows: tuple[str, ...]
    name: str = field(default="custom", compare=False)
    height: int = field(init=False, compare=False)
    width: int = field(init=False, compare=False)
    start: Cell = field(init=False, compare=False)
    goal: Cell = field(init=False, compare=False)
    walls: frozenset[Cell] = field(init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        # Accept any sequence of strings (lists from YAML) but store a tuple: the layout is a
        # cache key for the BFS helpers and must be immutable and hashable.
        if isinstance(self.rows, str):
            raise ValueError(f"maze layout {self.name!r}: rows must be a sequence of strings")
        rows = tuple(self.rows)
        object.__setattr__(self, "rows", rows)
        for r, row in enumerate(rows):
            if not isinstance(row, str):
                raise ValueError(f"maze layout {self.name!r}: row {r} is not a string: {row!r}")
        if not rows or not rows[0]:
            raise ValueError(f"maze layout {self.name!r}: needs at least one non-empty row")
        width = len(rows[0])
        specials: dict[str, list[Cell]] = {START: [], GOAL: []}
        walls: set[Cell] = set()
        for r, row in enumerate(rows):
            if len(row) != width:
                raise ValueError(
                    f"maze layout {self.name!r}: not rectangular, row {r} has width {len(row)}, "
                    f"row 0 has width {width}"
                )
            for c, char in enumerate(row):
                if char not in _LAYOUT_CHARS:
                    raise ValueError(
                        f"maze layout {self.name!r}: unknown character {char!r} at ({r}, {c}); "
                        f"allowed: {sorted(_LAYOUT_CHARS)}"
                    )
                if char == WALL:
                    walls.add((r, c))
                elif char in specials:
                    specials[char].append((r, c))
        for char, label in ((START, "start"), (GOAL, "goal")):
            if len(specials[char]) != 1:
                raise ValueError(
                    f"maze layout {self.name!r}: needs exactly one {label} cell {char!r}, "
                    f"found {len(specials[char])} at {specials[char]}"
                )
        object.__setattr__(self, "height", len(rows))
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "start", specials[START][0])
        object.__setattr__(self, "goal", specials[GOAL][0])
        object.__setattr__(self, "walls", frozenset(walls))
        if bfs_distances(self, self.goal)[self.start] == UNREACHABLE:
            raise ValueError(
                f"maze layout {self.name!r}: goal {self.goal} is not reachable from start "
                f"{self.start}"
            )

    @classmethod
    def from_spec(
        cls,
        size: Sequence[int],
        walls: Iterable[Sequence[int]] = (),
        start: Sequence[int] = (0, 0),
        goal: Sequence[int] | None = None,
        name: str = "custom",
    ) -> MazeLayout:
        """Build a layout from a size and wall list instead of ASCII rows.

        Args:
            size: ``(H, W)``, both ≥ 1.
            walls: Wall cells ``(r, c)``; duplicates are fine.
            start: Start cell, default the top-left corner.
            goal: Goal cell, default the bottom-right corner ``(H-1, W-1)``.
            name: Label for messages.

        Raises:
            ValueError: Bad size, a cell off the grid, start/goal on a wall or equal, or the goal
                unreachable.
        """
        height, width = as_cell(size, "size")
        if height < 1 or width < 1:
            raise ValueError(f"maze layout {name!r}: size must be positive, got {(height, width)}")
        start_cell = as_cell(start, "start")
        goal_cell = (height - 1, width - 1) if goal is None else as_cell(goal, "goal")
        wall_cells = {as_cell(w, "wall") for w in walls}
        for label, cell in [("start", start_cell), ("goal", goal_cell)] + [
            ("wall", w) for w in sorted(wall_cells)
        ]:
            if not (0 <= cell[0] < height and 0 <= cell[1] < width):
                raise ValueError(
                    f"maze layout {name!r}: {label} {cell} is off the {height}x{width} grid"
                )
        for label, cell in (("start", start_cell), ("goal", goal_cell)):
            if cell in wall_cells:
                raise ValueError(f"maze layout {name!r}: {label} {cell} is on a wall")
        if start_cell == goal_cell:
            raise ValueError(f"maze layout {name!r}: start and goal are the same cell {goal_cell}")
        grid = [
            [WALL if (r, c) in wall_cells else FREE for c in range(width)] for r in range(height)
        ]
        grid[start_cell[0]][start_cell[1]] = START
        grid[goal_cell[0]][goal_cell[1]] = GOAL
        return cls(tuple("".join(row) for row in grid), name=name)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return (self.height, self.width)

    def in_bounds(self, cell: Cell) -> bool:
        """Whether ``cell`` lies on the grid."""
        return 0 <= cell[0] < self.height and 0 <= cell[1] < self.width

    def is_free(self, cell: Cell) -> bool:
        """Whether ``cell`` is on the grid and not a wall."""
        return self.in_bounds(cell) and cell not in self.walls

    def free_cells(self) -> list[Cell]:
        """All non-wall cells in row-major order."""
        return [
            (r, c)
            for r in range(self.height)
            for c in range(self.width)
            if (r, c) not in self.walls
        ]


LAYOUTS: Final[Mapping[str, MazeLayout]] = {
    # §III.D: the paper's 5x5 example, (1,1) → (5,5) 1-indexed; the optimal path is the diagonal.
    "open5": MazeLayout(
        (
            "S....",
            ".....",
            ".....",
            ".....",
            "....G",
        ),
        name="open5",
    ),
    # A serpentine with two dead-end pockets. The only passage from row 2 to row 4 is column 0,
    # so the optimal path runs right, left, right (20 moves, see tests). The pocket at (3, 7)
    # would be a 12-move shortcut from (2, 6) if diagonal moves could cut the corner between the
    # walls (2, 7) and (3, 6); the corner rule forbids it. The room at the lower left is a
    # dead end.
    "maze8": MazeLayout(
        (
            "S.......",
            "######.#",
            ".......#",
            ".######.",
            "........",
            ".#####.#",
            "...#....",
            "...#...G",
        ),
        name="maze8",
    ),
    # Longer corridors, several dead ends and two routes of different length, so a greedy
    # "head for the goal" policy gets trapped and exploration from the start alone is slow.
    # Long corridors, dead ends and a loop: from the middle there is a short way down through
    # (8, 5) and a long one round the left side. The optimal path is 34 moves against a
    # Chebyshev distance of 11, and it first leads away from the goal (up and right, then back
    # left), so forward exploration from the start alone rarely finds the goal.
    "maze12": MazeLayout(
        (
            "S....#......",
            "####.#.####.",
            "...#.#.#....",
            ".#.#...#.###",
            ".#.#####....",
            ".#.....####.",
            ".#####.#....",
            ".....#.#.###",
            "####.....#..",
            "...#.#####.#",
            ".#...#......",
            ".###...####G",
        ),
        name="maze12",
    ),
}
"""Preset layouts by name (the registry's ``GridMaze-*`` ids point here)."""


def resolve_layout(layout: MazeLayout | str | Sequence[str]) -> MazeLayout:
    """Turn a preset name, ASCII rows or a ``MazeLayout`` into a ``MazeLayout``.

    Raises:
        ValueError: Unknown preset name (the message lists the valid ones) or invalid rows.
    """
    if isinstance(layout, MazeLayout):
        return layout
    if isinstance(layout, str):
        try:
            return LAYOUTS[layout]
        except KeyError:
            raise ValueError(
                f"unknown maze layout {layout!r}; valid presets: {sorted(LAYOUTS)}"
            ) from None
    return MazeLayout(tuple(layout))
