"""Grid maze (§III.A, §III.D, §III.E ``reverse_step``) and the env registry. No Ray."""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from bidirpen_ray.envs import (
    ACTION_INDEX,
    ACTION_NAMES,
    ENV_REGISTRY,
    INVERSE_ACTION,
    LAYOUTS,
    MOVES,
    OBS_DIRECTION,
    POSITION_SLICE,
    UNREACHABLE,
    Cell,
    Direction,
    GridMazeEnv,
    MazeLayout,
    available_envs,
    bfs_distances,
    env_creator,
    make_env,
    next_cell,
    optimal_action_mask,
    optimal_path,
    register_envs,
)

A = ACTION_INDEX  # short alias: A["down_right"]


@pytest.fixture(autouse=True)
def _warnings_are_errors() -> Iterator[None]:
    # check_env reports problems as warnings; "without warnings" is part of the contract.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def _cell(array: np.ndarray) -> Cell:
    return (int(array[0]), int(array[1]))


# -- gymnasium API -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name", [n for n in available_envs() if ENV_REGISTRY[n].family == "grid_maze"]
)
@pytest.mark.parametrize(
    "kwargs",
    [{}, {"reverse_probability": 0.5, "random_start": True, "render_mode": "ansi"}],
    ids=["default", "bidirectional"],
)
def test_check_env_is_clean(name: str, kwargs: dict[str, object]) -> None:
    # The unwrapped env from make_env has a spec, so check_env also tests every render mode.
    check_env(make_env(name, **kwargs).unwrapped)


def test_check_env_direct_construction() -> None:
    # Without a spec check_env can only warn that it cannot build other render modes.
    env = GridMazeEnv(size=(3, 4), walls=[(1, 1)], reverse_probability=0.5)
    check_env(env, skip_render_check=True)


def test_observation_layout_and_dtype() -> None:
    env = GridMazeEnv("maze8")
    obs, _info = env.reset(seed=0, options={"direction": "forward"})
    assert obs.dtype == np.float32
    assert obs in env.observation_space
    # [row/(H-1), col/(W-1), target_row/(H-1), target_col/(W-1), direction]
    np.testing.assert_allclose(obs, [0.0, 0.0, 1.0, 1.0, 0.0])
    np.testing.assert_array_equal(env.position_features(), obs[POSITION_SLICE])
    obs, _ = env.reset(seed=0, options={"direction": "reverse"})
    np.testing.assert_allclose(obs, [1.0, 1.0, 0.0, 0.0, 1.0])
    assert obs[OBS_DIRECTION] == 1.0


def test_info_keys_and_types() -> None:
    env = GridMazeEnv("open5")
    _, info = env.reset(seed=0, options={"direction": "reverse"})
    assert info["direction"] == "reverse"
    assert info["is_reverse"] is True
    for key in ("position", "target", "episode_start"):
        assert info[key].dtype == np.int64
        assert info[key].shape == (2,)
    assert _cell(info["position"]) == (4, 4)
    assert _cell(info["episode_start"]) == (4, 4)
    assert _cell(info["target"]) == (0, 0)
    assert info["optimal_actions"].dtype == np.bool_
    assert info["optimal_actions"].shape == (8,)
    assert info["success"] is False
    _, _, _, _, info = env.step(A["down_right"])  # reverse: moves up-left
    assert _cell(info["position"]) == (3, 3)
    assert set(info) >= {"direction", "is_reverse", "position", "target", "success"}


def test_render_ansi() -> None:
    env = GridMazeEnv("maze8", render_mode="ansi")
    env.reset(seed=0)
    text = env.render()
    assert isinstance(text, str)
    lines = text.splitlines()
    assert lines[0].startswith("maze8 forward")
    assert lines[1] == "@......."  # the agent covers the start
    assert lines[2] == "######.#"
    assert lines[8].endswith("G")
    assert GridMazeEnv("maze8").render() is None


# -- movement rules ----------------------------------------------------------------------------


def test_moves_table() -> None:
    assert [m.name for m in MOVES] == [
        "up",
        "down",
        "left",
        "right",
        "up_left",
        "up_right",
        "down_left",
        "down_right",
    ]
    for a, move in enumerate(MOVES):
        inverse = MOVES[INVERSE_ACTION[a]]
        assert (inverse.dr, inverse.dc) == (-move.dr, -move.dc)


def test_edges_block() -> None:
    open5 = LAYOUTS["open5"]
    for name in ("up", "left", "up_left", "up_right", "down_left"):
        assert next_cell(open5, (0, 0), A[name]) == (0, 0), name
    for name in ("down", "right", "down_right", "up_right", "down_left"):
        assert next_cell(open5, (4, 4), A[name]) == (4, 4), name
    assert next_cell(open5, (0, 0), A["down_right"]) == (1, 1)


def test_walls_block() -> None:
    layout = MazeLayout(("S#.", "...", "..G"))
    assert next_cell(layout, (0, 0), A["right"]) == (0, 0)  # into the wall
    assert next_cell(layout, (1, 1), A["up"]) == (1, 1)
    assert next_cell(layout, (1, 0), A["up_right"]) == (1, 0)  # diagonal onto the wall
    assert next_cell(layout, (0, 0), A["down"]) == (1, 0)


def test_corner_cutting_rule() -> None:
    # Two walls touching diagonally: (0,1) and (1,0). The diagonal (0,0) <-> (1,1) would pass
    # between them, so it is refused in both directions; with one of them free it is allowed.
    # (0,0) is then a free cell cut off from the rest (allowed, it is not S or G).
    squeeze = MazeLayout((".#S", "#..", "..G"))
    assert next_cell(squeeze, (0, 0), A["down_right"]) == (0, 0)
    assert next_cell(squeeze, (1, 1), A["up_left"]) == (1, 1)
    assert next_cell(squeeze, (0, 0), A["up_left"], "reverse") == (0, 0)
    assert next_cell(squeeze, (1, 1), A["down_right"], "reverse") == (1, 1)
    assert bfs_distances(squeeze, squeeze.goal)[0, 0] == UNREACHABLE


def test_corner_cutting_one_wall_allowed() -> None:
    one_wall = MazeLayout(("S#.", "...", "..G"))
    assert next_cell(one_wall, (0, 0), A["down_right"]) == (1, 1)
    assert next_cell(one_wall, (1, 1), A["up_left"]) == (0, 0)


def test_corner_rule_shapes_maze8() -> None:
    # maze8 (see LAYOUTS): (2,6) -> (3,7) would pass between the walls (2,7) and (3,6).
    maze8 = LAYOUTS["maze8"]
    assert (2, 7) in maze8.walls
    assert (3, 6) in maze8.walls
    assert next_cell(maze8, (2, 6), A["down_right"]) == (2, 6)
    assert next_cell(maze8, (3, 7), A["up_left"]) == (3, 7)


def test_reverse_inverts_moves() -> None:
    env = GridMazeEnv("open5")
    env.reset(seed=0, options={"direction": "reverse"})  # at the goal (4, 4)
    _, _, _, _, info = env.step(A["down_right"])
    assert _cell(info["position"]) == (3, 3)  # moved up-left
    open5 = LAYOUTS["open5"]
    for a in range(len(MOVES)):
        assert next_cell(open5, (2, 2), a, "reverse") == next_cell(open5, (2, 2), INVERSE_ACTION[a])


# -- BFS helpers -------------------------------------------------------------------------------


def test_open5_optimal_path_is_paper_diagonal() -> None:
    open5 = LAYOUTS["open5"]
    assert open5.start == (0, 0)
    assert open5.goal == (4, 4)
    # §III.D: (1,1) -> (2,2) -> (3,3) -> (4,4) -> (5,5), 1-indexed: 4 moves.
    assert bfs_distances(open5, open5.goal)[open5.start] == 4
    assert optimal_path(open5, open5.start, open5.goal) == [(i, i) for i in range(5)]


def test_maze8_optimal_path_hand_checked() -> None:
    # Hand count on the picture in LAYOUTS["maze8"]:
    #   (0,0) -> (0,5)        5 moves right
    #   -> (1,6) -> (2,5)     2 diagonals through the gap in row 1
    #   -> (2,1)              4 moves left
    #   -> (3,0) -> (4,1)     2 diagonals through the only gap in row 3
    #   -> (4,5)              4 moves right
    #   -> (5,6)              1 diagonal through the gap in row 5
    #   -> (7,7)              2 moves (Chebyshev distance 2 in the open corner)
    # = 20. Without the corner rule the (2,6) -> (3,7) diagonal would give 12.
    maze8 = LAYOUTS["maze8"]
    assert bfs_distances(maze8, maze8.goal)[maze8.start] == 20
    path = optimal_path(maze8, maze8.start, maze8.goal)
    assert len(path) == 21
    for waypoint in [(0, 5), (2, 1), (4, 1), (4, 5), (5, 6)]:
        assert waypoint in path
    # Not the straight diagonal.
    assert path[1] != (1, 1)


def test_maze12_is_harder() -> None:
    maze12 = LAYOUTS["maze12"]
    assert maze12.shape == (12, 12)
    assert bfs_distances(maze12, maze12.goal)[maze12.start] == 34


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_presets_have_no_unreachable_free_cells(name: str) -> None:
    layout = LAYOUTS[name]
    dist = bfs_distances(layout, layout.goal)
    assert all(dist[c] != UNREACHABLE for c in layout.free_cells())
    assert all(dist[w] == UNREACHABLE for w in layout.walls)


def test_bfs_table_is_read_only_and_cached() -> None:
    layout = LAYOUTS["maze8"]
    dist = bfs_distances(layout, layout.goal)
    assert dist is bfs_distances(MazeLayout(layout.rows), layout.goal)  # equal rows, one cache
    with pytest.raises(ValueError, match="read-only"):
        dist[0, 0] = 3
    with pytest.raises(ValueError, match="wall"):
        bfs_distances(layout, (1, 0))


def test_path_is_consecutive_moves() -> None:
    layout = LAYOUTS["maze12"]
    path = optimal_path(layout, layout.start, layout.goal)
    for a, b in itertools.pairwise(path):
        assert any(next_cell(layout, a, m) == b for m in range(len(MOVES)))


def test_mask_at_target_is_empty() -> None:
    open5 = LAYOUTS["open5"]
    assert not optimal_action_mask(open5, (4, 4), (4, 4), "forward").any()
    mask = optimal_action_mask(open5, (0, 0), (4, 4), "forward")
    assert [ACTION_NAMES[a] for a in np.flatnonzero(mask)] == ["down_right"]
    mask = optimal_action_mask(open5, (4, 4), (0, 0), "reverse")
    # In reverse, down_right moves up-left: it is the one action that closes the distance.
    assert [ACTION_NAMES[a] for a in np.flatnonzero(mask)] == ["down_right"]


def _greedy_rollout(env: GridMazeEnv, direction: Direction, start_cell: Cell) -> tuple[int, Cell]:
    """Follow the first optimal action until the episode ends; return (steps, final cell)."""
    _, info = env.reset(options={"direction": direction, "start_cell": start_cell})
    steps = 0
    terminated = truncated = False
    while not (terminated or truncated):
        action = int(np.argmax(info["optimal_actions"]))
        assert info["optimal_actions"][action], "no optimal action before the target"
        _, reward, terminated, truncated, info = env.step(action)
        steps += 1
        assert reward == (1.0 if terminated else 0.0)
    assert terminated
    assert info["success"]
    return steps, _cell(info["position"])


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_greedy_optimal_actions_reach_target_in_bfs_steps(name: str) -> None:
    layout = LAYOUTS[name]
    env = GridMazeEnv(layout, max_episode_steps=1000)
    dist = bfs_distances(layout, layout.goal)
    starts = [c for c in layout.free_cells() if c != layout.goal]
    for cell in starts:
        # Forward: from the cell to the goal.
        steps, end = _greedy_rollout(env, "forward", cell)
        assert (steps, end) == (int(dist[cell]), layout.goal), cell
        # Reverse: from the goal back to the cell, with inverted moves.
        steps, end = _greedy_rollout(env, "reverse", cell)
        assert (steps, end) == (int(dist[cell]), cell), cell


def test_every_masked_action_is_optimal() -> None:
    layout = LAYOUTS["maze12"]
    for direction in ("forward", "reverse"):
        dist = bfs_distances(layout, layout.start)
        for cell in layout.free_cells():
            mask = optimal_action_mask(layout, cell, layout.start, direction)
            for a in range(len(MOVES)):
                nxt = next_cell(layout, cell, a, direction)
                assert mask[a] == (dist[cell] > 0 and dist[nxt] == dist[cell] - 1)


# -- reference trajectories (§III.C) -----------------------------------------------------------


def test_reference_trajectory_forward_and_reverse() -> None:
    env = GridMazeEnv("maze8")
    env.reset(seed=0, options={"direction": "forward"})
    forward = env.reference_trajectory()
    assert forward.dtype == np.int64
    assert forward.shape == (21, 2)
    assert _cell(forward[0]) == (0, 0)
    assert _cell(forward[-1]) == (7, 7)
    env.reset(seed=0, options={"direction": "reverse"})
    reverse = env.reference_trajectory()
    np.testing.assert_array_equal(reverse, forward[::-1])


@pytest.mark.parametrize("direction", ["forward", "reverse"])
def test_reference_actions_walk_the_reference(direction: Direction) -> None:
    env = GridMazeEnv("maze12")
    _, info = env.reset(seed=0, options={"direction": direction})
    reference = env.reference_trajectory()
    for t, action in enumerate(env.reference_actions()):
        assert info["optimal_actions"][action]
        _, reward, terminated, _, info = env.step(action)
        np.testing.assert_array_equal(info["position"], reference[t + 1])
    assert terminated
    assert reward == 1.0


def test_reference_features_match_observation() -> None:
    env = GridMazeEnv("open5")
    obs, _ = env.reset(seed=0)
    features = env.reference_features(env.reference_trajectory())
    assert features.dtype == np.float32
    np.testing.assert_allclose(features[:, 0], np.linspace(0.0, 1.0, 5))
    np.testing.assert_array_equal(features[0], obs[POSITION_SLICE])
    # §III.D deviation in normalized units: (2,1) vs (2,2) 1-indexed is one column = 1/4.
    diff = env.reference_features([1, 0]) - env.reference_features([1, 1])
    assert float(np.sum(diff**2)) == pytest.approx(1 / 16)


# -- resets: direction, starts, seeding --------------------------------------------------------


def _start_sequence(env: GridMazeEnv, seed: int, n: int) -> list[tuple[str, Cell, Cell]]:
    env.reset(seed=seed)
    out = []
    for _ in range(n):
        _, info = env.reset()
        out.append((info["direction"], _cell(info["episode_start"]), _cell(info["target"])))
    return out


def test_seeded_resets_reproducible() -> None:
    def make() -> GridMazeEnv:
        return GridMazeEnv(
            "maze12", random_start=True, min_start_distance=5, reverse_probability=0.4
        )

    first = _start_sequence(make(), seed=123, n=50)
    assert first == _start_sequence(make(), seed=123, n=50)
    assert first != _start_sequence(make(), seed=124, n=50)
    assert len({start for _, start, _ in first}) > 5  # random starts really vary
    obs_a, _ = make().reset(seed=7)
    obs_b, _ = make().reset(seed=7)
    np.testing.assert_array_equal(obs_a, obs_b)


def test_random_start_respects_min_distance() -> None:
    layout = LAYOUTS["maze12"]
    dist = bfs_distances(layout, layout.goal)
    env = GridMazeEnv(layout, random_start=True, min_start_distance=20)
    for _, start, target in _start_sequence(env, seed=0, n=200):
        assert target == layout.goal
        assert dist[start] >= 20
    with pytest.raises(ValueError, match="min_start_distance"):
        GridMazeEnv("open5", random_start=True, min_start_distance=5)


def test_reverse_target_is_the_forward_start() -> None:
    env = GridMazeEnv("maze8", random_start=True)
    _, fwd = env.reset(seed=3, options={"direction": "forward"})
    _, rev = env.reset(seed=3, options={"direction": "reverse"})
    np.testing.assert_array_equal(rev["target"], fwd["episode_start"])
    np.testing.assert_array_equal(rev["episode_start"], LAYOUTS["maze8"].goal)


@pytest.mark.parametrize("lam", [0.0, 0.3, 1.0])
def test_reverse_fraction_matches_lambda(lam: float) -> None:
    n = 2000
    env = GridMazeEnv("open5", reverse_probability=lam)
    env.reset(seed=2024)
    reverse = sum(env.reset()[1]["is_reverse"] for _ in range(n))
    # Binomial(n, p): allow 4 standard deviations, sqrt(p(1-p)/n) ≈ 0.0102 at p = 0.3, so the
    # window is ±0.041; at p ∈ {0, 1} the count must be exact.
    tolerance = 4 * math.sqrt(lam * (1 - lam) / n)
    assert abs(reverse / n - lam) <= tolerance


def test_options_override_lambda() -> None:
    env = GridMazeEnv("open5", reverse_probability=1.0)
    _, info = env.reset(seed=0, options={"direction": "forward"})
    assert info["direction"] == "forward"
    env.reverse_probability = 0.0
    _, info = env.reset(options={"direction": "reverse", "start_cell": (2, 0)})
    assert _cell(info["target"]) == (2, 0)
    with pytest.raises(ValueError, match="reverse_probability"):
        env.reverse_probability = 1.5


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"direction": "sideways"}, "direction"),
        ({"start_cell": (4, 4)}, "differ from the goal"),
        ({"start_cell": (9, 9)}, "wall or off the grid"),
        ({"start": (0, 0)}, "unknown reset options"),
    ],
)
def test_bad_reset_options(options: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GridMazeEnv("open5").reset(seed=0, options=options)


# -- reward, termination, truncation -----------------------------------------------------------


def test_reward_and_termination() -> None:
    env = GridMazeEnv("open5")
    env.reset(seed=0)
    results = [env.step(A["down_right"]) for _ in range(4)]
    assert [r[1] for r in results] == [0.0, 0.0, 0.0, 1.0]
    assert [r[2] for r in results] == [False, False, False, True]
    assert not any(r[3] for r in results)
    assert results[-1][4]["success"]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(A["up"])


def test_truncation_at_max_episode_steps() -> None:
    env = GridMazeEnv("open5")
    assert env.max_episode_steps == 4 * (5 + 5)
    env = GridMazeEnv("open5", max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(A["up"])[2:4] for _ in range(3)]  # bumps into the top edge
    assert flags == [(False, False), (False, False), (False, True)]


def test_terminated_beats_truncated_on_last_step() -> None:
    env = GridMazeEnv("open5", max_episode_steps=4)
    env.reset(seed=0)
    for _ in range(4):
        _, reward, terminated, truncated, _ = env.step(A["down_right"])
    assert (reward, terminated, truncated) == (1.0, True, False)


def test_step_before_reset_and_bad_action() -> None:
    env = GridMazeEnv("open5")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(8)


# -- layout validation -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        ((), "at least one"),
        (("S..", ".G"), "not rectangular"),
        (("S.S", "..G"), "exactly one start"),
        (("S..", "..."), "exactly one goal"),
        (("S.x", "..G"), "unknown character"),
        (("S#.", "##G"), "not reachable"),
        (("S#.", "#.G"), "not reachable"),  # only via the forbidden corner cut
    ],
)
def test_layout_validation(rows: tuple[str, ...], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MazeLayout(rows)


def test_layout_from_spec_matches_rows() -> None:
    spec = MazeLayout.from_spec((3, 3), walls=[(0, 1)], start=(0, 0), goal=(2, 2))
    assert spec == MazeLayout(("S#.", "...", "..G"))
    env = GridMazeEnv(size=(3, 3), walls=[[0, 1]])  # lists, as YAML gives them
    assert env.layout == spec


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"size": (3, 3), "walls": [(5, 5)]}, "off the"),
        ({"size": (3, 3), "walls": [(0, 0)]}, "on a wall"),
        ({"size": (3, 3), "start": (2, 2)}, "same cell"),
        ({"size": (0, 3)}, "positive"),
        ({"size": (3, 3), "layout": "open5"}, "not both"),
        ({"walls": [(1, 1)]}, "need `size`"),
        ({"layout": "nope"}, "valid presets"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_env_constructor_validation(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GridMazeEnv(**kwargs)  # type: ignore[arg-type]


# -- registry ----------------------------------------------------------------------------------


def test_registry_names() -> None:
    grid = [n for n in available_envs() if ENV_REGISTRY[n].family == "grid_maze"]
    assert grid == ["GridMaze-12x12-v0", "GridMaze-5x5-v0", "GridMaze-8x8-v0"]
    maniskill = {n for n in available_envs() if ENV_REGISTRY[n].family == "maniskill"}
    assert maniskill == {"PickCube-v1", "PushCube-v1", "StackCube-v1", "PegInsertionSide-v1"}
    assert ENV_REGISTRY["GridMaze-8x8-v0"].kwargs["layout"] == "maze8"


def test_registry_unknown_name_lists_valid() -> None:
    with pytest.raises(ValueError, match="GridMaze-5x5-v0") as err:
        make_env("GridMaze-3x3-v0")
    assert "unknown env 'GridMaze-3x3-v0'" in str(err.value)


def test_register_envs_idempotent() -> None:
    register_envs()
    register_envs()  # a second gymnasium.register would warn (warnings are errors here)
    assert "GridMaze-12x12-v0" in gym.registry
    env = gym.make("GridMaze-12x12-v0")
    assert env.unwrapped.layout.name == "maze12"  # type: ignore[attr-defined]


def test_make_env_passes_kwargs_through() -> None:
    env = make_env("GridMaze-8x8-v0", max_episode_steps=7, reverse_probability=0.25)
    inner = env.unwrapped
    assert isinstance(inner, GridMazeEnv)
    assert inner.max_episode_steps == 7  # reaches the env, not a TimeLimit wrapper
    assert inner.reverse_probability == 0.25
    assert not isinstance(env, gym.wrappers.TimeLimit)


def test_env_creator_reads_name_and_env_kwargs() -> None:
    env = env_creator(
        {"name": "GridMaze-5x5-v0", "env_kwargs": {"random_start": True}, "penalty": {"rho": 1}}
    )
    assert isinstance(env.unwrapped, GridMazeEnv)
    assert env.unwrapped.random_start
    with pytest.raises(ValueError, match="needs 'name'"):
        env_creator({"env_kwargs": {}})
    with pytest.raises(ValueError, match="valid names"):
        env_creator({"name": "nope"})
