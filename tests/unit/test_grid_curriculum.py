"""The grid maze's reverse starts through the curriculum wrapper, as on ManiSkill (§III.C, RFCL)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bidirpen_ray.config import load_config
from bidirpen_ray.config.specs import curriculum_spec_for
from bidirpen_ray.curriculum.reset_wrapper import CurriculumResetWrapper, build_curricula
from bidirpen_ray.envs.demo_state_env import DemoStateEnv
from bidirpen_ray.envs.grid_layouts import LAYOUTS
from bidirpen_ray.envs.grid_maze import AGENT_CELL, GridMazeEnv
from bidirpen_ray.envs.grid_paths import optimal_action_mask, optimal_path
from bidirpen_ray.envs.registry import make_env
from bidirpen_ray.runtime.bridge import env_config_for
from bidirpen_ray.runtime.demos import prepare_demos
from bidirpen_ray.runtime.env_factory import make_training_env

MAZE8 = LAYOUTS["maze8"]


def _experiment(tmp_path: Path, forward_fraction: float) -> Any:
    exp = load_config(
        None,
        [
            f"env.demo_dir={tmp_path}",
            "env.num_demos=5",
            "curriculum.bidirectional=true",
            f"curriculum.forward_fraction={forward_fraction}",
        ],
    )
    prepare_demos(exp)
    return exp


def test_grid_env_is_a_demo_state_env() -> None:
    env = make_env("GridMaze-8x8-v0")
    assert isinstance(env.unwrapped, DemoStateEnv)
    assert env.unwrapped.task_id == "GridMaze-8x8-v0"  # type: ignore[attr-defined]
    assert GridMazeEnv("maze8").task_id == "GridMaze-maze8"


@pytest.mark.parametrize("cell", [(4, 3), (7, 7), (0, 0)])
def test_reset_to_state_starts_a_forward_episode_in_the_cell(cell: tuple[int, int]) -> None:
    env = GridMazeEnv("maze8", observation="onehot")
    obs, info = env.reset_to_state(3, {AGENT_CELL: np.array(cell)})
    assert tuple(info["position"]) == cell
    assert tuple(info["target"]) == MAZE8.goal
    assert info["is_reverse"] is False
    assert obs[-1] == 0.0  # ordinary dynamics: no reverse_step flag
    # τ* = the BFS path from the cell (the BFS demo's suffix), A* toward the goal.
    assert [tuple(c) for c in info["reference"]] == optimal_path(MAZE8, cell, MAZE8.goal)
    np.testing.assert_array_equal(
        info["optimal_actions"], optimal_action_mask(MAZE8, cell, MAZE8.goal, "forward")
    )
    assert info["success"] is (cell == MAZE8.goal)
    np.testing.assert_array_equal(env.demo_features(3, [{AGENT_CELL: cell}]), [cell])


def test_at_the_goal_a_staying_move_succeeds_and_a_leaving_one_does_not() -> None:
    env = GridMazeEnv("maze8")
    env.reset_to_state(0, {AGENT_CELL: MAZE8.goal})
    _, reward, terminated, _, _ = env.step(1)  # down: off the grid, stays on the goal
    assert (reward, terminated) == (1.0, True)
    env.reset_to_state(0, {AGENT_CELL: MAZE8.goal})
    _, reward, terminated, _, info = env.step(2)  # left: leaves the goal
    assert (reward, terminated, tuple(info["position"])) == (0.0, False, (7, 6))


@pytest.mark.parametrize(
    ("state", "match"),
    [({AGENT_CELL: (1, 0)}, "wall"), ({"cell": (0, 0)}, "agent_cell"), ({AGENT_CELL: 3}, "pair")],
)
def test_bad_demo_states_are_named(state: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GridMazeEnv("maze8").reset_to_state(0, state)


def test_training_env_gets_lambda_only_from_the_wrapper(tmp_path: Path) -> None:
    exp = _experiment(tmp_path, 0.5)
    env = make_training_env(env_config_for(exp))
    assert isinstance(env, CurriculumResetWrapper)
    assert env.reverse_probability == pytest.approx(0.5)
    assert env.unwrapped.reverse_probability == 0.0  # type: ignore[attr-defined]
    reverse = [env.reset()[1]["is_reverse"] for _ in range(400)]
    # 1 − λ = 0.5 of 400 resets: binomial sd 10, so ±50 is a 5-sd band.
    assert 150 <= sum(reverse) <= 250


def test_fresh_reverse_starts_are_demo_ends_then_follow_the_pointers(tmp_path: Path) -> None:
    exp = _experiment(tmp_path, 0.0)
    env = make_training_env(env_config_for(exp))
    assert isinstance(env, CurriculumResetWrapper)
    for _ in range(5):
        _, info = env.reset()
        demo = env.demos.trajectories[info["demo_id"]]
        assert info["is_reverse"] is True
        assert info["start_index"] == demo.length  # t_i starts at T_i
        assert tuple(info["position"]) == MAZE8.goal
        assert info["reset_seed"] == demo.seed

    # Move demo 0's pointer back to its start; its starts then lie on its own path.
    driver, _ = build_curricula(curriculum_spec_for(exp), env.references.demo_lengths)
    T0 = driver.demo_lengths[0]
    for _ in range(3 * T0):
        driver.record(0, driver.start_pointers[0], True)
    assert driver.start_pointers[0] == 0
    env.load_curriculum_state({"reverse": driver.state_dict()})
    seen = 0
    for _ in range(60):
        _, info = env.reset()
        if info["demo_id"] != 0:
            continue
        seen += 1
        k = info["start_index"]
        cells = env.demos.trajectories[0].env_states[AGENT_CELL]
        assert k <= 4
        assert tuple(info["position"]) == tuple(cells[k])
        # Reference = demo suffix from k = the BFS path from that cell; A* toward the goal.
        np.testing.assert_array_equal(np.asarray(info["reference"]), cells[k:])
        np.testing.assert_array_equal(
            info["optimal_actions"],
            optimal_action_mask(MAZE8, tuple(cells[k]), MAZE8.goal, "forward"),
        )
    assert seen >= 5


def test_reverse_episodes_get_rfcl_time_limits_and_report_outcomes(tmp_path: Path) -> None:
    exp = _experiment(tmp_path, 0.0)
    env = make_training_env(env_config_for(exp))
    assert isinstance(env, CurriculumResetWrapper)
    driver, _ = build_curricula(curriculum_spec_for(exp), env.references.demo_lengths)
    for i in range(driver.num_demos):
        for _ in range(3 * driver.demo_lengths[i]):
            driver.record(i, driver.start_pointers[i], True)
    env.load_curriculum_state({"reverse": driver.state_dict()})
    _, info = env.reset()
    demo = env.demos.trajectories[info["demo_id"]]
    limit = 16 + (demo.length - info["start_index"]) // 3
    steps, done, truncated = 0, False, False
    while not done:
        _, _, terminated, truncated, step_info = env.step(0)  # "up": never reaches the goal
        steps += 1
        done = terminated or truncated
        assert step_info["is_reverse"] is True
    assert (steps, truncated) == (limit, True)
    outcome = env.pop_curriculum_outcomes()[-1]
    assert (outcome["direction"], outcome["success"]) == ("reverse", False)
    assert outcome["start_index"] == info["start_index"]


def test_forward_starts_keep_the_grids_own_bfs_reference(tmp_path: Path) -> None:
    exp = _experiment(tmp_path, 1.0)
    env = make_training_env(env_config_for(exp))
    for _ in range(10):
        _, info = env.reset()
        assert info["is_reverse"] is False
        start = tuple(info["position"])
        assert [tuple(c) for c in info["reference"]] == optimal_path(MAZE8, start, MAZE8.goal)
        assert 0 <= info["reset_seed"] < 1000  # PLR's seed pool (forward curriculum)


def test_staged_schedule_runs_reverse_only_then_forward_only(tmp_path: Path) -> None:
    """RFCL's two stages (``curriculum.schedule: staged``): λ is ignored; every start is a
    reverse start until the driver's reverse curriculum reports its stage done, every start is
    a forward (PLR) start after."""
    exp = load_config(
        None,
        [
            f"env.demo_dir={tmp_path}",
            "env.num_demos=5",
            "curriculum.bidirectional=true",
            "curriculum.forward_fraction=0.9",
            "curriculum.schedule=staged",
        ],
    )
    prepare_demos(exp)
    env = make_training_env(env_config_for(exp))
    assert isinstance(env, CurriculumResetWrapper)
    assert all(env.reset()[1]["is_reverse"] for _ in range(50))
    driver, _ = build_curricula(curriculum_spec_for(exp), env.references.demo_lengths)
    # Solve every demo from its first state: pointers walk back to 0, then succeed from 0.
    for i in range(driver.num_demos):
        for _ in range(4 * driver.demo_lengths[i] + 4):
            driver.record(i, driver.start_pointers[i], True)
    assert driver.stage_done
    env.load_curriculum_state({"reverse": driver.state_dict()})
    starts = [env.reset()[1] for _ in range(50)]
    assert not any(info["is_reverse"] for info in starts)
    assert all(info["start_index"] == 0 for info in starts)
