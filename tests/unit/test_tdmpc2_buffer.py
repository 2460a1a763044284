"""TD-MPC2's sub-trajectory replay (§VI.D): windows of H + 1 observations inside one episode."""

from __future__ import annotations

import numpy as np
import pytest

from bidirpen_ray.algorithms.tdmpc2.subtrajectory_buffer import SubTrajectoryBuffer


def _episode(tag: float, length: int, start: int = 0) -> tuple[np.ndarray, ...]:
    """obs[t] = (tag, t); actions[t] = (t,); rewards[t] = tag + t / 1000."""
    t = np.arange(start, start + length + 1, dtype=np.float32)
    obs = np.stack([np.full_like(t, tag), t], axis=1)
    return obs, t[:-1, None], tag + t[:-1] / 1000


def test_pieces_of_one_episode_join_into_one() -> None:
    buffer = SubTrajectoryBuffer(horizon=3, capacity=1000)
    obs, act, rew = _episode(1.0, 10)
    buffer.add("a", obs[:5], act[:4], rew[:4], done=False)
    buffer.add("a", obs[4:], act[4:], rew[4:], done=True)
    assert buffer.num_episodes == 1
    assert len(buffer) == 10
    assert buffer.num_windows() == 8
    batch = buffer.sample(200, np.random.default_rng(0))
    steps = batch.obs[:, :, 1]  # [B, H + 1]
    assert np.array_equal(np.diff(steps, axis=1), np.ones((200, 3)))  # consecutive steps
    assert np.array_equal(batch.actions[:, :, 0], steps[:, :-1])  # a_t belongs to s_t
    with pytest.raises(ValueError, match="already finished"):
        buffer.add("a", obs[:2], act[:1], rew[:1], done=True)


def test_windows_never_cross_episodes_and_cover_starts_uniformly() -> None:
    buffer = SubTrajectoryBuffer(horizon=3, capacity=1000)
    for tag, length in ((1.0, 5), (2.0, 50), (3.0, 2)):  # the third is shorter than H
        buffer.add(str(tag), *_episode(tag, length), done=True)
    batch = buffer.sample(20_000, np.random.default_rng(0))
    tags = batch.obs[:, :, 0]  # [B, H + 1]
    assert np.all(tags == tags[:, :1])  # one episode per window
    assert not np.any(tags == 3.0)
    share = float(np.mean(tags[:, 0] == 1.0))
    assert share == pytest.approx(3 / 51, abs=0.01)  # 3 of the 51 valid starts
    starts = batch.obs[tags[:, 0] == 2.0, 0, 1]
    assert set(np.unique(starts)) == set(range(48))


def test_only_a_terminating_last_step_is_marked_terminated() -> None:
    buffer = SubTrajectoryBuffer(horizon=2, capacity=1000)
    buffer.add("term", *_episode(1.0, 4), done=True, terminated=True, direction=1)
    buffer.add("trunc", *_episode(2.0, 4), done=True, terminated=False)
    batch = buffer.sample(2000, np.random.default_rng(1))
    tags, steps = batch.obs[:, 0, 0], batch.obs[:, 0, 1]
    expected = (tags == 1.0) & (steps == 2)  # the window ending at the terminating step
    assert np.array_equal(batch.terminated[:, -1] == 1, expected)
    assert not batch.terminated[:, 0].any()
    assert np.array_equal(batch.direction == 1, tags == 1.0)
    assert np.allclose(batch.rewards, tags[:, None] + batch.obs[:, :-1, 1] / 1000)


def test_capacity_drops_the_oldest_episodes_first() -> None:
    buffer = SubTrajectoryBuffer(horizon=1, capacity=25)
    for i in range(4):
        buffer.add(str(i), *_episode(float(i), 10), done=True)
    assert buffer.num_episodes == 2
    assert len(buffer) == 20
    tags = set(buffer.sample(500, np.random.default_rng(0)).obs[:, 0, 0])
    assert tags == {2.0, 3.0}


def test_state_round_trip_keeps_every_episode() -> None:
    buffer = SubTrajectoryBuffer(horizon=2, capacity=100)
    buffer.add("x", *_episode(1.0, 6), done=True, terminated=True)
    buffer.add("y", *_episode(2.0, 3), done=False, direction=1)
    restored = SubTrajectoryBuffer(horizon=2, capacity=100)
    restored.set_state(buffer.get_state())
    assert len(restored) == len(buffer)
    assert restored.num_windows() == buffer.num_windows()
    a = buffer.sample(50, np.random.default_rng(3))
    b = restored.sample(50, np.random.default_rng(3))
    for x, y in zip(a.__dict__.values(), b.__dict__.values(), strict=True):
        assert np.array_equal(x, y)
    obs, act, rew = _episode(2.0, 3, start=3)
    restored.add("y", obs, act, rew, done=True)  # the open episode goes on after a restore
    assert restored.num_episodes == 2
    assert len(restored) == 12


def test_bad_pieces_and_sizes_are_refused() -> None:
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        SubTrajectoryBuffer(horizon=0, capacity=10)
    buffer = SubTrajectoryBuffer(horizon=3, capacity=10)
    obs, act, rew = _episode(1.0, 4)
    with pytest.raises(ValueError, match="len\\(obs\\) = len\\(actions\\) \\+ 1"):
        buffer.add("a", obs, act, rew[:2], done=True)
    with pytest.raises(ValueError, match="no stored episode"):
        buffer.sample(4, np.random.default_rng(0))
