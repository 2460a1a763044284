"""Curricula of the bidirectional learning scheme (§III.C), as Ray-free state machines.

* :class:`ReverseCurriculum` — RFCL per-demo reverse curriculum (Tao et al. 2024).
* :class:`ForwardCurriculum` — prioritized level replay over reset seeds (Jiang et al. 2021).

The gymnasium reset wrapper and the RLlib callback that drive them live beside these modules.
"""

from __future__ import annotations

from bidirpen_ray.curriculum.forward import ForwardCurriculum, rank_weights, success_score
from bidirpen_ray.curriculum.reverse import FrontierUpdate, ReverseCurriculum, StartChoice

__all__ = [
    "ForwardCurriculum",
    "FrontierUpdate",
    "ReverseCurriculum",
    "StartChoice",
    "rank_weights",
    "success_score",
]
