"""Bidirectional-penalty PPO (§VI.A): config, algorithm, learner, dual-value RL module."""

from bidirpen_ray.algorithms.bidir_ppo.bidir_ppo import BidirPPO, BidirPPOConfig

__all__ = ["BidirPPO", "BidirPPOConfig"]
