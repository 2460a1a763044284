"""``ExperimentConfig`` → :class:`BidirRLPDConfig` (registered in ``algorithms/registry.py``)."""

from __future__ import annotations

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

from bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd import BidirRLPDConfig
from bidirpen_ray.algorithms.bidir_sac.builder import sac_training
from bidirpen_ray.config.demos import rlpd_demo_spec
from bidirpen_ray.config.schema import ExperimentConfig


def bidir_rlpd_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """BidirRLPD for ``algorithm.name: rlpd``: SAC's settings plus ``algorithm.rlpd``."""
    rlpd = exp.algorithm.rlpd
    config = sac_training(BidirRLPDConfig(), exp)
    config.training(
        critic_ensemble_size=rlpd.critic_ensemble_size,
        critic_subset_size=rlpd.critic_subset_size,
        critic_layer_norm=rlpd.layer_norm,
        demo_fraction=rlpd.demo_fraction,
        demos=rlpd_demo_spec(exp),
        num_demos=rlpd.num_demos,
        utd_ratio=rlpd.utd_ratio,
        actor_update_every=rlpd.actor_update_every,
        backup_entropy=rlpd.backup_entropy,
        distill_weight=rlpd.distill_weight,
        critic_hiddens=None if rlpd.critic_hidden_sizes is None else list(rlpd.critic_hidden_sizes),
    )
    return config
