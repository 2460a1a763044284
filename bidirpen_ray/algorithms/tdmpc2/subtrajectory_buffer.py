"""TD-MPC2's replay: sub-trajectories of ``H + 1`` observations from inside one episode. Ray-free.

Hansen et al. train on ``B`` windows ``s_t … s_{t+H}``, ``a_t … a_{t+H−1}``, ``r_t … r_{t+H−1}``
drawn uniformly over every episode position where such a window fits. RLlib 2.60's
``EpisodeReplayBuffer`` has no such draw: ``sample(sample_episodes=True)`` returns one-step
episodes only, and its sequence rows (DreamerV3's layout) run on across episode boundaries
(``is_first`` marks where), so this buffer keeps episodes itself.

Episodes arrive in pieces (RLlib's EnvRunners return fragments of running episodes, all pieces
of one episode sharing its id, each piece's first observation repeating the last one of the piece
before); :meth:`SubTrajectoryBuffer.add` joins them. The reward stored is the one the model
learns (r' = r − ρ·p_t, shaped by the caller). Capacity counts env steps; the oldest episodes go
first.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class StoredEpisode:
    """``obs [L + 1, D]``, ``actions [L, A]``, ``rewards [L]``; ``terminated`` whether its last
    step ended it by termination; ``direction`` 0 forward, 1 reverse."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool = False
    direction: int = 0
    done: bool = field(default=False, compare=False)

    @property
    def length(self) -> int:
        return len(self.actions)


@dataclass(frozen=True)
class SubTrajectoryBatch:
    """``B`` windows, batch first (the layout RLlib's learners split and move): ``obs
    [B, H + 1, D]``, ``actions [B, H, A]``, ``rewards [B, H]``, ``terminated [B, H]`` (1 only on
    an episode's terminating last step) and ``direction [B]``."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    direction: np.ndarray


class SubTrajectoryBuffer:
    """Episodes by id (insertion order), sampled as windows of horizon ``horizon``.

    Args:
        horizon: H, the window's number of actions (>= 1).
        capacity: Env steps kept at most; whole episodes are dropped, oldest first.
    """

    def __init__(self, horizon: int, capacity: int) -> None:
        if horizon < 1:
            raise ValueError(f"sub-trajectory horizon must be >= 1, got {horizon}")
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1 env step, got {capacity}")
        self.horizon = horizon
        self.capacity = capacity
        self._episodes: OrderedDict[str, StoredEpisode] = OrderedDict()
        self._steps = 0
        # The episodes a window fits in and their window counts, kept between draws: episodes
        # arrive once per iteration, draws come once per gradient update.
        self._index: tuple[list[StoredEpisode], np.ndarray] | None = None

    def __len__(self) -> int:
        """Env steps stored."""
        return self._steps

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def add(
        self,
        episode_id: str,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        *,
        done: bool,
        terminated: bool = False,
        direction: int = 0,
    ) -> None:
        """Add one piece of episode ``episode_id`` (``obs`` one longer than ``actions``); a
        later piece of the same episode continues it (its ``obs[0]`` is the stored last one)."""
        obs = np.asarray(obs, dtype=np.float32)
        actions = np.asarray(actions, dtype=np.float32)
        rewards = np.asarray(rewards, dtype=np.float32).reshape(-1)
        if len(obs) != len(actions) + 1 or len(rewards) != len(actions):
            raise ValueError(
                f"an episode piece needs len(obs) = len(actions) + 1 = len(rewards) + 1, got "
                f"{len(obs)}, {len(actions)}, {len(rewards)}"
            )
        self._index = None
        known = self._episodes.pop(episode_id, None)
        if known is not None:
            if known.done:
                raise ValueError(f"episode {episode_id!r} was already finished")
            obs = np.concatenate([known.obs, obs[1:]])
            actions = np.concatenate([known.actions, actions])
            rewards = np.concatenate([known.rewards, rewards])
            self._steps -= known.length
        self._episodes[episode_id] = StoredEpisode(
            obs, actions, rewards, terminated and done, direction, done
        )
        self._steps += len(actions)
        while self._steps > self.capacity and len(self._episodes) > 1:
            _, oldest = self._episodes.popitem(last=False)
            self._steps -= oldest.length

    def _windows(self) -> tuple[list[StoredEpisode], np.ndarray]:
        """The episodes at least H steps long and how many windows each holds."""
        if self._index is None:
            episodes = [e for e in self._episodes.values() if e.length >= self.horizon]
            counts = np.array([e.length - self.horizon + 1 for e in episodes], dtype=np.int64)
            self._index = (episodes, counts)
        return self._index

    def num_windows(self) -> int:
        """How many windows the stored episodes hold (every start with H actions after it)."""
        return int(self._windows()[1].sum())

    def sample(self, batch_size: int, rng: np.random.Generator) -> SubTrajectoryBatch:
        """``batch_size`` windows drawn uniformly (with replacement) over every valid start.

        Raises:
            ValueError: No stored episode is H steps long yet.
        """
        episodes, counts = self._windows()
        if not len(episodes):
            raise ValueError(
                f"no stored episode has the {self.horizon} steps of one window yet "
                f"({self.num_episodes} episodes, {len(self)} steps)"
            )
        flat = rng.integers(0, int(counts.sum()), size=batch_size)
        ends = np.cumsum(counts)
        which = np.searchsorted(ends, flat, side="right")
        starts = flat - (ends[which] - counts[which])
        h = self.horizon
        obs = np.stack([episodes[i].obs[s : s + h + 1] for i, s in zip(which, starts, strict=True)])
        actions = np.stack(
            [episodes[i].actions[s : s + h] for i, s in zip(which, starts, strict=True)]
        )
        rewards = np.stack(
            [episodes[i].rewards[s : s + h] for i, s in zip(which, starts, strict=True)]
        )
        terminated = np.zeros((batch_size, h), dtype=np.float32)
        for row, (i, s) in enumerate(zip(which, starts, strict=True)):
            if episodes[i].terminated and s + h == episodes[i].length:
                terminated[row, -1] = 1.0
        direction = np.array([episodes[i].direction for i in which], dtype=np.int64)
        return SubTrajectoryBatch(obs, actions, rewards, terminated, direction)

    def get_state(self) -> dict[str, Any]:
        """Everything stored, as plain arrays (for checkpoints)."""
        return {
            "horizon": self.horizon,
            "capacity": self.capacity,
            "episodes": [
                (k, e.obs, e.actions, e.rewards, e.terminated, e.direction, e.done)
                for k, e in self._episodes.items()
            ],
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Replace the contents with :meth:`get_state`'s."""
        self._episodes = OrderedDict(
            (k, StoredEpisode(o, a, r, t, d, done)) for k, o, a, r, t, d, done in state["episodes"]
        )
        self._steps = sum(e.length for e in self._episodes.values())
        self._index = None
