"""Optimal demonstrations on the grid maze: BFS paths replayed through the real env.

The grid's "motion planner" is breadth-first search: for every reset seed the demo is the env's
own reference actions (``reference_actions()``) executed step by step, so a demo's observations,
rewards and infos are exactly what an agent following τ* would see (DESIGN.md: demos are generated
per reset seed). Used as RLPD's offline half (Ball et al. 2023) and to fit π_target by behaviour
cloning for the β·KL term (§III.B, §VI.A).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from bidirpen_ray.envs.factory import make_training_env


@dataclass(frozen=True)
class Demo:
    """One demonstration: ``T`` transitions, ``obs`` has ``T + 1`` rows (the last is final)."""

    seed: int
    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    infos: list[dict[str, Any]]

    def __len__(self) -> int:
        return len(self.actions)


def generate_grid_demos(env_config: dict[str, Any], n: int, *, seed: int = 0) -> list[Demo]:
    """Replay the BFS reference of ``n`` forward resets (seeds ``seed … seed + n − 1``).

    Args:
        env_config: A trial ``env_config`` (``config.bridge.env_config_for``); the demos start
            forward (the ordinary initial distribution) whatever its reverse share, and carry the
            shaped rewards when the penalty is on (an optimal path costs nothing).
        n: Number of demos.
        seed: First reset seed.

    Raises:
        ValueError: ``n < 1``, or a replayed reference that does not reach the goal (a broken
            reference would silently poison every consumer).
    """
    if n < 1:
        raise ValueError(f"number of demos must be >= 1, got {n}")
    env = make_training_env(env_config)
    demos = []
    try:
        for i in range(n):
            obs, info = env.reset(seed=seed + i, options={"direction": "forward"})
            actions = np.asarray(env.unwrapped.reference_actions(), dtype=np.int64)  # type: ignore[attr-defined]
            observations, rewards, infos = [obs], [], [info]
            terminated = False
            for action in actions:
                obs, reward, terminated, truncated, info = env.step(action)
                observations.append(obs)
                rewards.append(float(reward))
                infos.append(info)
                if terminated or truncated:
                    break
            if not terminated:
                raise ValueError(f"the reference of reset seed {seed + i} did not reach the goal")
            demos.append(
                Demo(
                    seed=seed + i,
                    obs=np.asarray(observations, dtype=np.float32),
                    actions=actions[: len(rewards)],
                    rewards=np.asarray(rewards, dtype=np.float32),
                    terminated=terminated,
                    infos=infos,
                )
            )
    finally:
        env.close()
    return demos
