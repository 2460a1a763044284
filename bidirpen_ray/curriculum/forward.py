"""Forward curriculum: prioritized level replay over reset seeds (PLR, Jiang et al. 2021; §III.C).

Each reset seed is a "level" of the task's ordinary initial-state distribution. The curriculum
keeps, per seed i, the outcomes of its last ``score_window`` recorded episodes and turns them
into a replay distribution:

* **Score** S_i = p_i (1 − p_i), with p_i the success rate over the seed's last
  ``score_window`` episodes. This is the Bernoulli variance of the seed's outcome: it is highest
  (1/4) for seeds solved about half of the time, and 0 for seeds that are always solved or never
  solved — the "partial success highest" rule of docs/method.md (and the spirit of RFCL's forward
  curriculum, which replays the initial states the policy solves only sometimes). Successes are
  used rather than raw returns because returns are task-scaled and a high-but-constant return
  says nothing about whether the seed is still being learned; returns are kept for
  :meth:`ForwardCurriculum.progress` only.
* **Rank transform** h(S_i) = 1 / rank(S_i), ranks in descending score order with ties sharing
  the best rank ("competition" ranking 1, 2, 2, 4), so equal scores get equal probability;
  P_S(i) ∝ h(S_i)^(1/temperature).
* **Staleness** P_C(i) ∝ c − C_i, with c the number of recorded episodes and C_i the value of c
  when seed i was last recorded (uniform if all staleness is 0).
* **Mixture** P = (1 − staleness_coef) P_S + staleness_coef · P_C.

Jiang et al. write the temperature β and the staleness coefficient ρ; here those two letters are
kept for the paper's KL weight β and penalty weight ρ, so this module names the PLR coefficients
by their words (docs/method.md "Forward curriculum (PLR)").

Seeds with no recorded episode yet ("unseen") come first: while any exist, P is uniform over
them, so in a sample → play → record loop every seed is visited once before any is replayed.

"Last sampled" of PLR is taken as "last recorded": the driver-side callback records outcomes
while EnvRunners sample from pushed copies, so recording is the one event every copy agrees on.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

# Keys of :meth:`ForwardCurriculum.progress` (logged under ``env_runners/`` by the callback).
from bidirpen_ray.metrics import (
    FORWARD_MAX_PROBABILITY,
    FORWARD_MEAN_SCORE,
    FORWARD_RECENT_RETURN_MEAN,
    FORWARD_RECENT_SUCCESS_RATE,
    FORWARD_SEEN_FRACTION,
)
from bidirpen_ray.specs import ForwardCurriculumSpec

logger = logging.getLogger(__name__)


_STATE_VERSION = 1


def success_score(successes: Sequence[bool]) -> float:
    """Score S = p (1 − p) of a seed, p = mean of its recent successes (0 for no episodes).

    >>> success_score([True, False, True, False])
    0.25
    >>> success_score([True, True]), success_score([False])
    (0.0, 0.0)
    """
    if not successes:
        return 0.0
    p = sum(bool(s) for s in successes) / len(successes)
    return p * (1.0 - p)


def rank_weights(scores: np.ndarray, temperature: float) -> np.ndarray:
    """PLR rank prioritisation P_S(i) ∝ (1 / rank(S_i))^(1/temperature), ties share the best rank.

    >>> rank_weights(np.array([0.25, 0.0, 0.0]), temperature=0.5).round(4).tolist()
    [0.6667, 0.1667, 0.1667]
    """
    ranks = 1.0 + (scores[None, :] > scores[:, None]).sum(axis=1)
    h = (1.0 / ranks) ** (1.0 / temperature)
    weights: np.ndarray = h / h.sum()
    return weights


class ForwardCurriculum:
    """Prioritized level replay over reset seeds (Jiang et al. 2021, "Prioritized Level Replay").

    Args:
        seeds: The reset seeds to replay (non-empty, distinct).
        settings: The rank transform's temperature (> 0; a small one concentrates on the top
            ranks), the staleness distribution's weight in [0, 1] and how many recent episodes
            per seed enter its score (≥ 1); validated by the model itself. Its seed pool
            (``first_seed``, ``num_seeds``) is the caller's to turn into ``seeds``.
        rng_seed: Seed of the internal generator used when ``sample_seed`` gets no ``rng``.

    Raises:
        ValueError: ``seeds`` is empty or holds a seed twice.
    """

    def __init__(
        self,
        seeds: Sequence[int],
        settings: ForwardCurriculumSpec,
        *,
        rng_seed: int | None = None,
    ) -> None:
        seed_list = [int(s) for s in seeds]
        if not seed_list:
            raise ValueError("seeds must hold at least one seed, got an empty sequence")
        if len(set(seed_list)) != len(seed_list):
            raise ValueError(f"seeds must be distinct, got {seed_list}")
        self._seeds: tuple[int, ...] = tuple(seed_list)
        self._index = {s: i for i, s in enumerate(seed_list)}
        self._temperature = settings.temperature
        self._rho = settings.staleness_coef
        self._window = settings.score_window
        self._rng = np.random.default_rng(rng_seed)
        n = len(seed_list)
        # Per-instance windows (one deque per seed, never shared through the class).
        self._successes: list[deque[bool]] = [deque(maxlen=self._window) for _ in range(n)]
        self._returns: list[deque[float]] = [deque(maxlen=self._window) for _ in range(n)]
        self._last_recorded = np.zeros(n, dtype=np.int64)  # C_i
        self._episode_count = 0  # c

    @property
    def seeds(self) -> tuple[int, ...]:
        """The seeds, in the order of :meth:`probabilities`."""
        return self._seeds

    @property
    def seen(self) -> np.ndarray:
        """Whether each seed has at least one recorded episode."""
        return np.array([len(w) > 0 for w in self._successes], dtype=bool)

    def scores(self) -> np.ndarray:
        """S_i = p_i (1 − p_i) per seed (0 for unseen seeds)."""
        return np.array([success_score(w) for w in self._successes], dtype=np.float64)

    def probabilities(self) -> np.ndarray:
        """Replay distribution P over :attr:`seeds`.

        Uniform over unseen seeds while there are any; else
        (1 − staleness_coef) P_S + staleness_coef · P_C.
        """
        seen = self.seen
        if not seen.all():
            unseen = (~seen).astype(np.float64)
            uniform: np.ndarray = unseen / unseen.sum()
            return uniform
        p_score = rank_weights(self.scores(), self._temperature)
        staleness = (self._episode_count - self._last_recorded).astype(np.float64)
        total = staleness.sum()
        n = len(self._seeds)
        p_stale = staleness / total if total > 0 else np.full(n, 1.0 / n)
        probs: np.ndarray = (1.0 - self._rho) * p_score + self._rho * p_stale
        return probs

    def sample_seed(self, rng: np.random.Generator | None = None) -> int:
        """Draw a reset seed from :meth:`probabilities`.

        Args:
            rng: Generator to draw from; the internal one (seeded by ``rng_seed``) if None.
        """
        gen = self._rng if rng is None else rng
        return self._seeds[int(gen.choice(len(self._seeds), p=self.probabilities()))]

    def record(self, seed: int, episode_return: float, success: bool) -> None:
        """Record one forward episode played from ``seed``; updates c, C_i and the window.

        Raises:
            ValueError: ``seed`` is not one of this curriculum's seeds.
        """
        i = self._index.get(int(seed))
        if i is None:
            raise ValueError(
                f"seed must be one of this curriculum's {len(self._seeds)} seeds, got {seed}"
            )
        self._episode_count += 1
        self._last_recorded[i] = self._episode_count
        self._successes[i].append(bool(success))
        self._returns[i].append(float(episode_return))

    def progress(self) -> dict[str, float]:
        """Metrics: share of seen seeds, mean score, recent success rate and return over the
        seen seeds' windows, and the largest replay probability (how peaked P is)."""
        seen = self.seen
        recent_successes = [s for w in self._successes for s in w]
        recent_returns = [r for w in self._returns for r in w]
        return {
            FORWARD_SEEN_FRACTION: float(seen.mean()),
            FORWARD_MEAN_SCORE: float(self.scores()[seen].mean()) if seen.any() else 0.0,
            FORWARD_RECENT_SUCCESS_RATE: (
                float(np.mean(recent_successes)) if recent_successes else 0.0
            ),
            FORWARD_RECENT_RETURN_MEAN: float(np.mean(recent_returns)) if recent_returns else 0.0,
            FORWARD_MAX_PROBABILITY: float(self.probabilities().max()),
        }

    def state_dict(self) -> dict[str, Any]:
        """Plain JSON-able state: windows, c, C_i and the internal rng (coefficients are config)."""
        return {
            "version": _STATE_VERSION,
            "seeds": list(self._seeds),
            "successes": [list(w) for w in self._successes],
            "returns": [list(w) for w in self._returns],
            "last_recorded": [int(c) for c in self._last_recorded],
            "episode_count": self._episode_count,
            "rng_state": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`.

        Raises:
            ValueError: The state is of another version, has other seeds, or windows longer
                than ``score_window`` / counters outside their ranges.
        """
        if state.get("version") != _STATE_VERSION:
            raise ValueError(f"state version must be {_STATE_VERSION}, got {state.get('version')}")
        if [int(s) for s in state["seeds"]] != list(self._seeds):
            raise ValueError("state seeds do not match this curriculum's seeds")
        n = len(self._seeds)
        successes, returns = state["successes"], state["returns"]
        last = [int(c) for c in state["last_recorded"]]
        count = int(state["episode_count"])
        if len(successes) != n or len(returns) != n or len(last) != n:
            raise ValueError(f"state successes, returns and last_recorded must have {n} entries")
        if any(len(w) > self._window for w in (*successes, *returns)):
            raise ValueError(f"state windows must hold at most score_window = {self._window}")
        if count < 0 or any(not 0 <= c <= count for c in last):
            raise ValueError(f"state last_recorded must lie in [0, episode_count = {count}]")
        self._successes = [deque((bool(s) for s in w), maxlen=self._window) for w in successes]
        self._returns = [deque((float(r) for r in w), maxlen=self._window) for w in returns]
        self._last_recorded = np.array(last, dtype=np.int64)
        self._episode_count = count
        self._rng.bit_generator.state = state["rng_state"]
