"""ppo_kl's π_target and RLPD's offline buffer read the one demo dataset (§VI.A–B)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

from bidirpen_ray.algorithms.bidir_ppo.target_policy import demo_pairs, fit_target_policy
from bidirpen_ray.algorithms.demo_episodes import demo_episodes_for
from bidirpen_ray.algorithms.demo_episodes.grid import demo_to_episode
from bidirpen_ray.config import load_config
from bidirpen_ray.demos.grid_demos import write_grid_demos
from bidirpen_ray.demos.maniskill_format import DemoDataset, DemoFileError, load_demos
from bidirpen_ray.envs.registry import make_env

TASK = "GridMaze-8x8-v0"
KWARGS = {"random_start": True, "min_start_distance": 4, "observation": "onehot"}


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> DemoDataset:
    path = write_grid_demos(TASK, KWARGS, 4, tmp_path_factory.mktemp("demos") / "grid.h5")
    return load_demos(path, env_id=TASK)


@pytest.fixture(scope="module")
def env_spaces() -> tuple[spaces.Space, spaces.Discrete]:
    env = make_env(TASK, **KWARGS)
    return env.observation_space, env.action_space  # type: ignore[return-value]


def _penalty(*overrides: str) -> object:
    exp = load_config(None, ["penalty.enabled=true", "penalty.rho=0.5", *overrides])
    return exp.penalty_spec()


def test_bc_pairs_are_the_demo_steps(demos: DemoDataset, env_spaces: tuple) -> None:
    obs_space, action_space = env_spaces
    obs, actions = demo_pairs(demos, 3, obs_space, action_space)
    steps = sum(t.length for t in demos.trajectories[:3])
    assert obs.shape == (steps, obs_space.shape[0])
    assert actions.dtype == np.int64
    first = demos.trajectories[0]
    np.testing.assert_array_equal(obs[: first.length], first.obs[:-1])
    np.testing.assert_array_equal(actions[: first.length], first.actions[:, 0])


def test_bc_fits_the_demo_moves(demos: DemoDataset, env_spaces: tuple) -> None:
    obs_space, action_space = env_spaces
    obs, actions = demo_pairs(demos, 4, obs_space, action_space)
    policy = fit_target_policy(obs, actions, action_space, hidden=[32], epochs=200, lr=1e-2, seed=0)
    import torch

    with torch.no_grad():
        chosen = policy(torch.as_tensor(obs)).argmax(-1).numpy()
    # Every demo step's state has one BFS move in the data: the fit reproduces all of them.
    assert (chosen == actions).mean() == 1.0


@pytest.mark.parametrize(
    ("num_demos", "obs_shape", "match"),
    [(5, None, "holds 4"), (2, (5,), r"policy's are \(5,\)")],
)
def test_bc_pairs_refuse_what_does_not_fit(
    demos: DemoDataset, env_spaces: tuple, num_demos: int, obs_shape: tuple | None, match: str
) -> None:
    obs_space, action_space = env_spaces
    if obs_shape is not None:
        obs_space = spaces.Box(0.0, 1.0, obs_shape)
    with pytest.raises(DemoFileError, match=match):
        demo_pairs(demos, num_demos, obs_space, action_space)


def test_rlpd_demo_episode_follows_the_info_contract(demos: DemoDataset, env_spaces: tuple) -> None:
    traj = demos.trajectories[0]
    episode = demo_to_episode(traj, None, *env_spaces)
    assert len(episode) == traj.length
    assert episode.is_terminated
    infos = episode.get_infos()
    assert all(info["is_demo"] and not info["is_reverse"] for info in infos)
    np.testing.assert_array_equal(infos[0]["optimal_actions"], traj.optimal_actions[0])
    assert [info["elapsed_steps"] for info in infos] == list(range(traj.length + 1))
    np.testing.assert_array_equal(episode.get_rewards(), traj.rewards)
    # actions_taken grows by the demo's moves.
    assert infos[-1]["actions_taken"].sum() == len(set(traj.actions[:, 0].astype(int)))


def test_rlpd_demo_rewards_are_shaped_by_the_same_penalty(
    demos: DemoDataset, env_spaces: tuple
) -> None:
    traj = demos.trajectories[0]
    # Off-reference: an optimal path that is its own reference costs nothing (r' = r).
    episode = demo_to_episode(traj, _penalty(), *env_spaces)
    np.testing.assert_allclose(episode.get_rewards(), traj.rewards)
    assert [i["penalty"] for i in episode.get_infos()[1:]] == [0.0] * traj.length
    # Coverage (§III.D): the moves the demo never used cost C_unused each, on the last step.
    episode = demo_to_episode(traj, _penalty("penalty.unused_mode=coverage"), *env_spaces)
    unused = 8 - len(set(traj.actions[:, 0].astype(int)))
    expected = np.asarray(traj.rewards, dtype=np.float64)
    expected[-1] -= 0.5 * 0.5 * 0.3 * 1.0 * unused  # ρ · ω_F · ω_unused · C_unused · #unused
    np.testing.assert_allclose(episode.get_rewards(), expected)


def test_rlpd_buffer_holds_exactly_the_first_demos(
    demos: DemoDataset, env_spaces: tuple, tmp_path: Path
) -> None:
    episodes = demo_episodes_for(demos, 3, None, *env_spaces)
    assert sum(len(e) for e in episodes) == sum(t.length for t in demos.trajectories[:3])
    with pytest.raises(DemoFileError, match=r"5 demos asked for \(env\.num_demos\)"):
        demo_episodes_for(demos, 5, None, *env_spaces)
    with pytest.raises(DemoFileError, match="discrete"):
        demo_episodes_for(demos, 1, None, env_spaces[0], spaces.Box(-1.0, 1.0, (2,)))
