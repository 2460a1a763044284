"""Alternating rounds of cases with different update counts per call, in ms per update.

Cases are :class:`sac_bench.timing.Case` objects (``run(step)`` is one call of
``steps_per_call`` updates; ``prepare(n)`` readies ``n`` calls outside the timer) timed by
:data:`sac_bench.timing.CLOCK` (process CPU time unless ``--clock wall``). A block is as many
calls as make about ``updates`` updates (at least one call), warm-up likewise; the case order
rotates from round to round; every ratio is the median of within-round ratios.
"""

from __future__ import annotations

import logging
import statistics
from collections.abc import Sequence

from sac_bench.timing import Case

logger = logging.getLogger("floor_bench")


def calls_for(case: Case, updates: int) -> int:
    """Calls per block: about ``updates`` updates, at least one call."""
    return max(1, round(updates / case.steps_per_call))


def alternate_ms(
    cases: Sequence[Case], *, warmup: int, updates: int, rounds: int
) -> dict[str, list[float]]:
    """Milliseconds per update of every case, one value per round, after about ``warmup``
    warm-up updates per case (at least one call; none with ``warmup`` 0)."""
    for case in cases:
        if warmup:
            case.block(calls_for(case, warmup))
    ms: dict[str, list[float]] = {c.name: [] for c in cases}
    for r in range(rounds):
        order = list(cases[r % len(cases) :]) + list(cases[: r % len(cases)])
        for case in order:
            calls = calls_for(case, updates)
            seconds = case.block(calls)
            ms[case.name].append(1000.0 * seconds / (calls * case.steps_per_call))
        logger.debug("round %d: %s", r, {k: round(v[-1], 3) for k, v in ms.items()})
    return ms


def ratio_ms(ms: dict[str, list[float]], num: str, den: str) -> float:
    """Median over rounds of the within-round time ratio ``num / den``."""
    return statistics.median(a / b for a, b in zip(ms[num], ms[den], strict=True))
