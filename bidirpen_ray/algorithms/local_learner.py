"""Settings for learners that run inside the driver process (``num_learners=0``, local mode)."""

from __future__ import annotations

import logging
from typing import Any

import torch

logger = logging.getLogger(__name__)


def limit_local_torch_threads(config: Any) -> None:
    """Give a local learner (``num_learners=0``) torch threads for its CPU share only.

    A local learner runs in the driver process, whose torch intra-op pool RLlib leaves at one
    thread per core. For SAC's small MLPs and batches that pool costs far more than it gains: on
    a 2-core machine with the other core busy, one update of a 3-layer MLP took ~100 ms with 2
    threads and ~0.5 ms with 1. Remote learners get their share from Ray (``OMP_NUM_THREADS``).
    """
    if getattr(config, "num_learners", 0) != 0:
        return
    share = config.num_cpus_per_learner
    threads = 1 if share == "auto" else max(1, int(share))
    if torch.get_num_threads() > threads:
        logger.debug("local learner: torch threads %d -> %d", torch.get_num_threads(), threads)
        torch.set_num_threads(threads)
