"""``ExperimentConfig`` → RLlib's stock ``SACConfig`` (``algorithm.name: rllib_sac``).

The reference row the RLPD study's benchmarks compare against: RLlib's SAC exactly as RLlib ships it
(twin Q, Huber critic loss, its prioritized episode replay, its ``target_entropy: auto`` = −|A|,
entropy in the target), trained on the task's ordinary starts with the env's own reward -- no
penalty, no curriculum, no demonstrations (the schema refuses those switches for it). Only the
shared hyper-parameters (``algorithm.sac``, ``gamma``, ``hidden_sizes``) are passed, so the row
differs from ``sac`` / ``rlpd`` by the method, not by the budget or the network size.
"""

from __future__ import annotations

from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.algorithms.sac import SACConfig

from bidirpen_ray.algorithms.bidir_sac.builder import sac_model_config, shared_sac_settings
from bidirpen_ray.config.schema import ExperimentConfig

#: RLlib's default replay for SAC (``SACConfig().replay_buffer_config["type"]`` in 2.60).
STOCK_REPLAY_BUFFER = "PrioritizedEpisodeReplayBuffer"


def rllib_sac_config(exp: ExperimentConfig) -> AlgorithmConfig:
    """Stock ``SACConfig`` with the experiment's shared SAC settings; the bridge adds the env,
    runners, callbacks and seed."""
    config = SACConfig().training(**shared_sac_settings(exp, STOCK_REPLAY_BUFFER))
    config.rl_module(model_config=sac_model_config(exp))
    return config
