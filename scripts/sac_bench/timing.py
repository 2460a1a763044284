"""Timing of the SAC/RLPD update benchmarks: the clock, cases, alternating rounds, ratios.

Every rate is gradient steps per second, timed by process CPU time (``--clock cpu``, default: on
a shared machine other jobs take the core away mid-block, which wall time would count;
``--clock wall`` is there too), the median over rounds in which the cases alternate (order
rotated each round); every ratio is the median of within-round ratios.
"""

from __future__ import annotations

import contextlib
import logging
import platform
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from torch.profiler import record_function

logger = logging.getLogger("sac_bench")


class Clock:
    """The timer of every rate: process CPU time (default; robust on a shared machine, where
    other jobs take the core away mid-block) or wall time (``--clock wall``)."""

    def __init__(self) -> None:
        self.now: Callable[[], float] = time.process_time

    def use(self, name: str) -> None:
        if name not in CLOCKS:
            raise ValueError(f"--clock must be one of {sorted(CLOCKS)}, got {name!r}")
        self.now = CLOCKS[name]


CLOCKS: dict[str, Callable[[], float]] = {"cpu": time.process_time, "wall": time.perf_counter}
CLOCK = Clock()


class PhaseClock:
    """``with PHASE(name):`` labels a phase for ``torch.profiler`` and, while ``seconds`` is a
    dict, adds its :data:`CLOCK` time there (a few µs per phase)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] | None = None

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        with record_function(name):
            if self.seconds is None:
                yield
                return
            tick = CLOCK.now()
            try:
                yield
            finally:
                self.seconds[name] = self.seconds.get(name, 0.0) + CLOCK.now() - tick


PHASE = PhaseClock()


class Case:
    """A named thing to time: ``run(step)`` performs one update; ``prepare(n)`` (outside the
    timer) readies the next ``n`` calls, e.g. fresh replay samples."""

    def __init__(
        self,
        name: str,
        run: Callable[[int], Any],
        prepare: Callable[[int], None] | None = None,
        *,
        steps_per_call: int = 1,
    ) -> None:
        self.name, self.run, self.prepare = name, run, prepare
        self.steps_per_call = steps_per_call
        self.step = 0

    def block(self, n: int) -> float:
        """Seconds for ``n`` consecutive updates."""
        if self.prepare is not None:
            self.prepare(n)
        tick = CLOCK.now()
        for _ in range(n):
            self.run(self.step)
            self.step += 1
        return CLOCK.now() - tick


def alternate(
    cases: Sequence[Case], *, warmup: int, updates: int, rounds: int
) -> dict[str, list[float]]:
    """Gradient steps/s of every case per round (``updates`` calls per block); the case order
    rotates from round to round."""
    for case in cases:
        case.block(warmup)
    rates: dict[str, list[float]] = {c.name: [] for c in cases}
    for r in range(rounds):
        order = list(cases[r % len(cases) :]) + list(cases[: r % len(cases)])
        for case in order:
            rates[case.name].append(updates * case.steps_per_call / case.block(updates))
        logger.debug("round %d: %s", r, {k: round(v[-1], 2) for k, v in rates.items()})
    return rates


def ratio(rates: dict[str, list[float]], num: str, den: str) -> float:
    """Median over rounds of the within-round ratio ``num / den`` of update rates."""
    return statistics.median(a / b for a, b in zip(rates[num], rates[den], strict=True))


class Feed:
    """A queue of ready inputs for a case: ``prepare(n)`` makes ``n`` (outside the timer),
    ``pop()`` hands out the next."""

    def __init__(self, make: Callable[[], Any]) -> None:
        self.make = make
        self.queue: list[Any] = []

    def prepare(self, n: int) -> None:
        self.queue = [self.make() for _ in range(n)]

    def pop(self) -> Any:
        return self.queue.pop()


def cpu_model() -> str:
    """The processor's model name (``/proc/cpuinfo``), else the platform's machine type."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()
