"""Bidirectional-penalty SAC (§VI.E): config, algorithm, learner, policy-penalty term."""

from bidirpen_ray.algorithms.bidir_sac.bidir_sac import BidirSAC, BidirSACConfig

__all__ = ["BidirSAC", "BidirSACConfig"]
