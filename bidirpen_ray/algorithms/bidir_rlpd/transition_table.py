"""RLPD's replay as numpy columns: transitions extracted once, batches sampled by index (§VI.B).

RLPD takes many gradient steps per env step (``utd_ratio``), each on a fresh batch of B
single-step transitions. Building those batches the RLlib way -- one ``SingleAgentEpisode`` per
sampled transition, then the learner connector pipeline walking every one of them in Python --
costs tens of milliseconds per batch of 256 (``scripts/bench_sac_learner.py``), as much as the
gradient step itself at RFCL's network sizes. Here each transition is turned into columns once,
when its episode enters the buffer, with the same info reading the connector pieces do
(:mod:`bidirpen_ray.connectors.add_transition_penalty_to_batch`, the direction and demo tags of
:mod:`bidirpen_ray.connectors.add_info_column_to_batch`); a batch is then one fancy-index per
column and goes to ``LearnerGroup.update(batch=...)``, which converts it to tensors without the
connector pipeline. RLlib's own replay buffers store episodes (they serve sequence models and
n-step returns); uniform one-step replay needs only this, so it is written here.

Columns of a transition ``(s_t, a_t, r'_t, s_{t+1})``: ``obs``, ``new_obs``, ``actions``,
``rewards`` (the stored reward, penalty-shaped by the env wrapper or, for demos, by the same
penalty path), ``terminateds`` (1 only on a terminal last step; a time-limit truncation
bootstraps), ``is_reverse`` and ``is_demo`` (float tags), ``step_penalty`` (p of the step, 0
without a penalty wrapper), and, for the §VI.E policy term, ``optimal_actions`` (A*_{s_t},
discrete) or ``reference_action`` (a*_t, continuous) of the step's start info.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from ray.rllib.core.columns import Columns

from bidirpen_ray import info_keys
from bidirpen_ray.connectors.add_info_column_to_batch import IS_DEMO, IS_REVERSE
from bidirpen_ray.connectors.add_transition_penalty_to_batch import (
    OPTIMAL_ACTIONS,
    REFERENCE_ACTION,
    STEP_PENALTY,
    stack_start_infos,
)

__all__ = ["REFERENCE_ACTION", "TransitionTable", "transition_columns"]


def transition_columns(
    episodes: Sequence[Any],
    *,
    optimal_actions: int | None = None,
    reference_action: int | None = None,
) -> dict[str, np.ndarray]:
    """Every transition of ``episodes`` (RLlib ``SingleAgentEpisode`` s or chunks) as columns.

    Args:
        episodes: Episodes (chunks allowed: each chunk holds its steps' observations, the one
            after its last step included, and infos, as RLlib's EnvRunners return them).
        optimal_actions: |A|: also read A*_{s_t} (``info_keys.OPTIMAL_ACTIONS``) of every
            start info; None skips the column.
        reference_action: action dim: also read a*_t (``info_keys.REFERENCE_ACTION``) of every
            start info; None skips the column.

    Raises:
        ValueError: a start info lacks the asked-for key, or holds one of another shape.
    """
    parts: dict[str, list[np.ndarray]] = {}
    for episode in episodes:
        n = len(episode)
        if n == 0:
            continue
        obs = np.asarray(episode.get_observations(slice(0, n + 1)), dtype=np.float32)
        infos = episode.get_infos(slice(0, n + 1))
        terminateds = np.zeros(n, dtype=np.float32)
        terminateds[-1] = float(episode.is_terminated)
        columns = {
            Columns.OBS: obs[:-1],
            Columns.NEXT_OBS: obs[1:],
            Columns.ACTIONS: np.asarray(episode.get_actions(slice(0, n))),
            Columns.REWARDS: np.asarray(episode.get_rewards(slice(0, n)), dtype=np.float32),
            Columns.TERMINATEDS: terminateds,
            IS_REVERSE: np.full(n, float(bool(infos[0].get(info_keys.IS_REVERSE))), np.float32),
            IS_DEMO: np.full(n, float(bool(infos[0].get(info_keys.IS_DEMO))), np.float32),
            STEP_PENALTY: np.asarray(
                [float(info.get(info_keys.STEP_PENALTY, 0.0)) for info in infos[1:]],
                dtype=np.float32,
            ),
        }
        if optimal_actions is not None:
            columns[OPTIMAL_ACTIONS] = stack_start_infos(
                infos[:-1], OPTIMAL_ACTIONS, (optimal_actions,), bool, "A*_s from the env"
            )
        if reference_action is not None:
            columns[REFERENCE_ACTION] = stack_start_infos(
                infos[:-1], REFERENCE_ACTION, (reference_action,), np.float32, "a*_t from the demos"
            )
        for name, values in columns.items():
            parts.setdefault(name, []).append(values)
    return {name: np.concatenate(values) for name, values in parts.items()}


class TransitionTable:
    """A ring buffer of single-step transitions, one numpy array per column.

    Args:
        capacity: Transitions kept; the oldest are overwritten first.
        seed: Seed of the sampling generator.
    """

    def __init__(self, capacity: int, seed: int | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.rng = np.random.default_rng(seed)
        self._columns: dict[str, np.ndarray] = {}
        self._size = 0
        self._next = 0
        self.added = 0

    def __len__(self) -> int:
        return self._size

    @property
    def column_names(self) -> tuple[str, ...]:
        return tuple(self._columns)

    def add(self, columns: Mapping[str, np.ndarray]) -> int:
        """Append rows (every column the same length and the same names as before)."""
        if not columns:
            return 0
        lengths = {len(v) for v in columns.values()}
        if len(lengths) != 1:
            raise ValueError(
                f"columns of different lengths: { {k: len(v) for k, v in columns.items()} }"
            )
        (n,) = lengths
        if not self._columns:
            self._columns = {
                name: np.zeros((self.capacity, *np.shape(v)[1:]), dtype=np.asarray(v).dtype)
                for name, v in columns.items()
            }
        elif set(columns) != set(self._columns):
            raise ValueError(
                f"columns {sorted(columns)} differ from the table's {sorted(self._columns)}"
            )
        if n > self.capacity:  # only the newest `capacity` rows survive anyway
            columns = {k: v[-self.capacity :] for k, v in columns.items()}
            n = self.capacity
        index = (self._next + np.arange(n)) % self.capacity
        for name, values in columns.items():
            self._columns[name][index] = values
        self._next = int((self._next + n) % self.capacity)
        self._size = min(self._size + n, self.capacity)
        self.added += n
        return n

    def sample(self, n: int) -> dict[str, np.ndarray]:
        """``n`` rows drawn uniformly with replacement."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty transition table")
        index = self.rng.integers(self._size, size=n)
        return {name: values[index] for name, values in self._columns.items()}

    def sample_all(self) -> dict[str, np.ndarray]:
        """Every row held, oldest first (copies)."""
        order = (
            (self._next + np.arange(self._size)) % self.capacity
            if self._size == self.capacity
            else np.arange(self._size)
        )
        return {name: values[order] for name, values in self._columns.items()}

    def get_state(self) -> dict[str, Any]:
        """Everything a checkpoint needs to go on: the rows held (oldest first), the capacity,
        the count added and the sampling rng's state."""
        return {
            "capacity": self.capacity,
            "columns": self.sample_all(),
            "added": self.added,
            "rng": self.rng.bit_generator.state,
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> TransitionTable:
        """A table holding :meth:`get_state`'s rows (in their order, so a table that had not
        wrapped around samples the same rows as before for the same rng state)."""
        table = cls(int(state["capacity"]))
        table.add(state["columns"])
        table.added = int(state["added"])
        table.rng.bit_generator.state = state["rng"]
        return table
