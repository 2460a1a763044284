"""RLPD at ``pushcube_rlpd.yaml``'s sizes: the plain update (b) and our learner's call (c).

* (b) :func:`sac_bench.plain.sac_update` (CleanRL style, batched stacked-weight critic ensemble)
  with the config's E, subset, LayerNorm, actor frequency, entropy backup, γ, τ and lr;
* (c) ``LearnerGroup.update(batch=<n·B transition columns>, minibatch_size=B)``, the call of
  :meth:`~bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd.BidirRLPD.training_step`, with n the
  updates one training step owes (``utd_ratio`` × env steps sampled per step) and each B-row
  minibatch starting with round(``demo_fraction`` · B) demo rows, as ``symmetric_batch`` builds
  them (so the distillation term runs).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from sac_bench.learners import ReplaySource, RLlibLearner, training_call
from sac_bench.nets import Sizes
from sac_bench.plain import PlainSAC, PlainSpec, random_batch, sac_update
from sac_bench.timing import Case

from .common import Section, learner_group


class SymmetricSource(ReplaySource):
    """:class:`sac_bench.learners.ReplaySource` whose B-row minibatches start with
    ``demo_rows`` rows tagged ``is_demo`` (BidirRLPD's symmetric sampling)."""

    def __init__(self, sizes: Sizes, gamma: float, columns_kwargs: Any, demo_rows: int) -> None:
        super().__init__(sizes, gamma, columns_kwargs)
        self.demo_rows = demo_rows

    def columns(self, rows: int) -> Any:
        from ray.rllib.core import DEFAULT_MODULE_ID

        from bidirpen_ray.connectors.add_info_column_to_batch import IS_DEMO

        batch = super().columns(rows)
        size = self.sizes.batch
        is_demo = np.zeros(rows, np.float32)
        for start in range(0, rows, size):
            is_demo[start : start + self.demo_rows] = 1.0
        batch.policy_batches[DEFAULT_MODULE_ID][IS_DEMO] = is_demo
        return batch


def updates_per_training_step(exp: Any, config: Any) -> int:
    """Gradient steps one ``training_step`` owes: ``utd_ratio`` × env steps it samples
    (rollout fragment × envs per runner × runners, the local one when there are none)."""
    env_steps = (
        config.get_rollout_fragment_length()
        * exp.env.num_envs_per_env_runner
        * max(1, exp.algorithm.num_env_runners)
    )
    return max(1, round(exp.algorithm.rlpd.utd_ratio * env_steps))


def sections(exp: Any, obs_space: Any, act_space: Any, args: Any) -> list[Section]:
    """The ``update`` row group of RLPD."""
    from bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd import policy_term_columns

    config, group, learner = learner_group(exp, obs_space, act_space)
    rlpd = config.rlpd
    sizes = Sizes(
        obs=int(obs_space.shape[0]),
        act=int(act_space.shape[0]),
        batch=int(config.train_batch_size_per_learner),
        hidden=tuple(exp.algorithm.hidden_sizes),
    )
    spec = PlainSpec.of_rlpd(
        config,
        tau=config.tau,
        lr=exp.algorithm.sac.critic_lr,
    )
    columns_kwargs = policy_term_columns(act_space, learner.penalty, config.sac.policy_penalty)
    rl = RLlibLearner("bidir_rlpd", group, learner, spec, columns_kwargs)
    steps = updates_per_training_step(exp, config)
    demo_rows = round(rlpd.demo_fraction * sizes.batch)
    source = SymmetricSource(sizes, config.gamma, columns_kwargs, demo_rows)
    ours = training_call(rl, source, steps)
    ours.name = "ours"

    torch.manual_seed(0)
    sac = PlainSAC.build(sizes, spec)
    batch = random_batch(sizes)
    k = spec.actor_update_freq  # one call covers both branches of the actor schedule

    def plain_call(step: int) -> None:
        for i in range(k):
            sac_update(sac, batch, step * k + i)

    plain = Case("plain", plain_call, steps_per_call=k)
    info = {
        "plain": "sac_bench.plain.sac_update (batched ensemble)",
        "ours": f"LearnerGroup.update(batch={steps}xB cols, minibatch_size=B)",
        "sizes": {
            "obs": sizes.obs,
            "act": sizes.act,
            "batch": sizes.batch,
            "hidden": list(sizes.hidden),
            "ensemble": spec.ensemble,
            "subset": spec.subset,
            "actor_update_every": spec.actor_update_freq,
            "demo_rows": demo_rows,
            "updates_per_call": steps,
        },
    }
    return [Section("update", plain, ours, info=info)]
