"""``ExperimentConfig`` → :class:`BidirRLPDConfig` (registered in ``algorithms/registry.py``)."""

from __future__ import annotations

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

from bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd import BidirRLPDConfig
from bidirpen_ray.algorithms.bidir_sac.builder import sac_training
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.config.specs import rlpd_demo_spec


def bidir_rlpd_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """BidirRLPD for ``algorithm.name: rlpd``: SAC's settings, ``algorithm.rlpd`` whole and the
    demo dataset of its offline half."""
    config = sac_training(BidirRLPDConfig(), exp)
    config.training(rlpd_settings=exp.algorithm.rlpd, demos=rlpd_demo_spec(exp))
    return config
