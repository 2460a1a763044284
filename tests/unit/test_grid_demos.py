"""Grid BFS demos in ManiSkill's trajectory format, the one demo type (§III.C; docs/method.md
"Reference trajectories")."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from bidirpen_ray.config import load_config
from bidirpen_ray.config.demos import demo_path_for
from bidirpen_ray.config.specs import demo_spec_for
from bidirpen_ray.demos.cache import default_demo_path, ensure_demos
from bidirpen_ray.demos.grid_demos import write_grid_demos
from bidirpen_ray.demos.maniskill_format import DemoFileError, load_demos
from bidirpen_ray.envs.grid_maze import CONTROL_MODE, GridMazeEnv
from bidirpen_ray.envs.grid_paths import bfs_distances, next_cell, optimal_action_mask
from bidirpen_ray.envs.registry import make_env
from bidirpen_ray.runtime.demos import prepare_demos
from bidirpen_ray.specs import DemoSpec

KWARGS = {"random_start": True, "min_start_distance": 4, "observation": "onehot"}
TASK = "GridMaze-8x8-v0"


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("demos") / "grid.h5"
    return write_grid_demos(TASK, KWARGS, 6, path)


def test_written_pair_has_maniskill_layout(demo_file: Path) -> None:
    meta = json.loads(demo_file.with_suffix(".json").read_text())
    assert meta["env_info"] == {"env_id": TASK, "env_kwargs": KWARGS, "max_episode_steps": 64}
    assert meta["source_type"] == "bfs"
    episodes = meta["episodes"]
    assert [e["reset_kwargs"]["seed"] for e in episodes] == [0, 1, 2, 3, 4, 5]
    assert {e["control_mode"] for e in episodes} == {CONTROL_MODE}
    with h5py.File(demo_file) as f:
        for e in episodes:
            group = f[f"traj_{e['episode_id']}"]
            T = e["elapsed_steps"]
            assert group["actions"].shape == (T, 1)
            assert group["env_states/agent_cell"].shape == (T + 1, 2)
            assert group["obs"].shape == (T + 1, 2 * 64 + 1)
            assert group["optimal_actions"].shape == (T + 1, 8)
            # Sparse reward and success on the last step only.
            assert group["rewards"][()].tolist() == [0.0] * (T - 1) + [1.0]
            assert group["success"][()].tolist() == [False] * (T - 1) + [True]
    demos = load_demos(demo_file, env_id=TASK, control_mode=CONTROL_MODE)
    assert demos.seeds == (0, 1, 2, 3, 4, 5)
    assert all(t.succeeded for t in demos.trajectories)


def test_demos_are_the_bfs_paths_of_their_reset_seeds(demo_file: Path) -> None:
    env = make_env(TASK, **KWARGS)
    layout = env.unwrapped.layout  # type: ignore[attr-defined]
    goal_distance = bfs_distances(layout, layout.goal)
    for traj in load_demos(demo_file).trajectories:
        obs, info = env.reset(seed=traj.seed)
        cells = traj.env_states["agent_cell"]
        # The demo of seed s starts where a training reset with seed s starts.
        assert tuple(cells[0]) == tuple(info["position"])
        np.testing.assert_array_equal(traj.obs[0], obs)
        assert traj.length == goal_distance[tuple(cells[0])]
        for k, action in enumerate(traj.actions[:, 0].astype(int)):
            assert traj.optimal_actions is not None
            np.testing.assert_array_equal(
                traj.optimal_actions[k],
                optimal_action_mask(layout, tuple(cells[k]), layout.goal, "forward"),
            )
            assert traj.optimal_actions[k][action]
            assert next_cell(layout, tuple(cells[k]), action) == tuple(cells[k + 1])
        assert tuple(cells[-1]) == layout.goal


def test_cached_file_names_follow_the_grid_options(tmp_path: Path) -> None:
    assert default_demo_path(tmp_path, TASK, KWARGS) == (
        tmp_path / TASK / "bfs" / "trajectory.onehot.random4.h5"
    )
    fixed = {**KWARGS, "random_start": False, "observation": "coordinates"}
    assert default_demo_path(tmp_path, TASK, fixed).name == "trajectory.coordinates.fixed.h5"
    exp = load_config(None, [f"env.demo_dir={tmp_path}", "curriculum.bidirectional=true"])
    assert demo_path_for(exp) == default_demo_path(tmp_path, TASK, KWARGS)


def test_ensure_demos_generates_once_then_reuses(tmp_path: Path) -> None:
    path = default_demo_path(tmp_path, TASK, KWARGS)
    spec = DemoSpec(str(path), TASK, generate=True, num_demos=3, env_kwargs=KWARGS)
    assert ensure_demos(spec) == path
    assert len(load_demos(path).trajectories) == 3
    stamp = path.stat().st_mtime_ns
    assert ensure_demos(spec) == path
    assert path.stat().st_mtime_ns == stamp
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name, path.stem + ".json"]


def test_ensure_demos_refuses_a_cached_file_of_other_options(tmp_path: Path) -> None:
    path = tmp_path / "grid.h5"
    write_grid_demos(TASK, KWARGS, 2, path)
    other = {**KWARGS, "min_start_distance": 6}
    spec = DemoSpec(str(path), TASK, generate=True, num_demos=2, env_kwargs=other)
    with pytest.raises(DemoFileError, match="delete the pair"):
        ensure_demos(spec)


def test_a_missing_user_file_is_not_generated(tmp_path: Path) -> None:
    missing = tmp_path / "mine.h5"
    spec = DemoSpec(str(missing), TASK, generate=False, num_demos=2, env_kwargs=KWARGS)
    with pytest.raises(DemoFileError, match="file not found"):
        ensure_demos(spec)
    assert not missing.exists()


def test_one_demo_count_serves_every_consumer(tmp_path: Path) -> None:
    base = [f"env.demo_dir={tmp_path}", "env.num_demos=3"]
    for algo in ("ppo_kl", "rlpd"):
        exp = load_config(None, [*base, f"algorithm.name={algo}"])
        assert demo_spec_for(exp).num_demos == 3
        assert prepare_demos(exp) == Path(demo_spec_for(exp).path)
    assert len(load_demos(demo_spec_for(exp).path).trajectories) == 3
    # Forward-only PPO reads no demos at all.
    assert prepare_demos(load_config(None, [*base, "penalty.enabled=true"])) is None


def test_a_cache_holding_fewer_demos_is_extended_keeping_its_first_ones(tmp_path: Path) -> None:
    base = [f"env.demo_dir={tmp_path}", "algorithm.name=rlpd"]
    path = prepare_demos(load_config(None, [*base, "env.num_demos=2"]))
    assert path is not None
    before = load_demos(path).trajectories
    assert prepare_demos(load_config(None, [*base, "env.num_demos=5"])) == path
    after = load_demos(path).trajectories
    assert len(after) == 5
    assert [t.seed for t in after[:2]] == [t.seed for t in before]
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(after, before, strict=False))
    # Asking for fewer again reads the first ones and leaves the file alone.
    stamp = path.stat().st_mtime_ns
    exp = load_config(None, [*base, "env.num_demos=4"])
    assert prepare_demos(exp) == path
    assert path.stat().st_mtime_ns == stamp


def test_a_user_file_with_fewer_demos_is_refused_naming_the_count(
    tmp_path: Path, demo_file: Path
) -> None:
    held = len(load_demos(demo_file).trajectories)
    exp = load_config(
        None,
        [
            f"env.name={TASK}",
            f"env.demos={demo_file}",
            f"env.num_demos={held + 1}",
            "curriculum.bidirectional=true",
        ],
    )
    with pytest.raises(DemoFileError, match=rf"env\.num_demos = {held + 1}, but the file holds"):
        prepare_demos(exp)
    # Unset, the run reads all of a user's file.
    exp = load_config(None, [f"env.name={TASK}", f"env.demos={demo_file}"])
    assert demo_spec_for(exp).num_demos is None


def test_the_old_per_algorithm_counts_say_what_replaced_them() -> None:
    from bidirpen_ray.config.loader import ConfigError

    for key in ("algorithm.rlpd.num_demos", "algorithm.dp.num_demos"):
        with pytest.raises(ConfigError, match=rf"{key} is gone; .*set env\.num_demos"):
            load_config(None, [f"{key}=4"])


def test_reverse_step_env_cannot_record_demos(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="forward episodes"):
        write_grid_demos(TASK, {**KWARGS, "reverse_probability": 1.0}, 1, tmp_path / "x.h5")
    assert GridMazeEnv("maze8").control_mode == CONTROL_MODE
