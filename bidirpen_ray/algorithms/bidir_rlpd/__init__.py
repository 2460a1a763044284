"""RLPD with bidirectional penalties (§VI.B, Ball et al. 2023): config, algorithm, parts."""

from bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd import BidirRLPD, BidirRLPDConfig

__all__ = ["BidirRLPD", "BidirRLPDConfig"]
