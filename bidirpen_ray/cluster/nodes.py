"""Wait for a Ray cluster's nodes (the batch script's step between starting Ray and the driver)."""

from __future__ import annotations

import logging
import socket
import time

logger = logging.getLogger(__name__)


def wait_for_nodes(address: str, count: int, timeout: float) -> int:
    """Connect to the GCS at ``address`` and wait until ``count`` nodes are alive.

    Returns the number alive at the end (``>= count`` on success). Ray's token comes from the
    environment (``RAY_AUTH_MODE`` / ``RAY_AUTH_TOKEN_PATH``), as for every other client.
    """
    import ray

    deadline = time.monotonic() + timeout
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"GCS address {address!r} is not HOST:PORT")
    # ray.init blocks for about a minute on a GCS that is not listening yet (its own connect
    # timeout), past our deadline: wait for the port to accept first.
    while not _accepts(host, int(port)):
        if time.monotonic() > deadline:
            logger.info("nothing listens at %s after %.0f s", address, timeout)
            return 0
        time.sleep(0.5)
    while True:
        try:
            ray.init(address=address, logging_level=logging.ERROR, log_to_driver=False)
            break
        except ConnectionError:
            if time.monotonic() > deadline:
                return 0
            time.sleep(1.0)
    try:
        alive = 0
        while time.monotonic() < deadline:
            alive = sum(1 for node in ray.nodes() if node["Alive"])
            if alive >= count:
                break
            time.sleep(1.0)
        logger.info("%d of %d nodes alive at %s", alive, count, address)
        return alive
    finally:
        ray.shutdown()


def _accepts(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=1.0):
            return True
    except OSError:
        return False
