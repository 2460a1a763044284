"""TD-MPC2 at ``pushcube_tdmpc2.yaml``'s sizes: the update and the MPPI planning step.

* update (b): the package's Ray-free losses (``tdmpc2/losses.py``: ``world_model_loss`` +
  ``policy_prior_loss``) on a :class:`~bidirpen_ray.algorithms.tdmpc2.world_model.WorldModel`,
  one backward pass, the learner's three Adams (encoder at ``lr · enc_lr_scale``, the rest of the
  model, the policy prior with ε = 1e-5) each clipped to global norm 20, then the target EMA --
  the arithmetic of ``TDMPC2TorchLearner``;
* update (c): ``LearnerGroup.update(batch=<B numpy sub-trajectories>, timesteps=...)``, the call
  :meth:`~bidirpen_ray.algorithms.tdmpc2.tdmpc2.TDMPC2.training_step` makes per update;
* plan (b): ``MPPIPlanner.plan(model, model.encode(obs), warm_start=...)`` for one env,
  warm-started from the call before as in an episode;
* plan (c): the RL module's ``forward_exploration`` (what the EnvRunner calls per env step) on a
  copy of the learner's module with planning on, its state fed back.
"""

from __future__ import annotations

import argparse
import copy
from typing import Any

import numpy as np
import torch
from bench_tdmpc2 import random_batch
from sac_bench.timing import Case, Feed

from bidirpen_ray.algorithms.tdmpc2.losses import (
    LossCoefficients,
    RunningScale,
    SubTrajectories,
    policy_prior_loss,
    world_model_loss,
)
from bidirpen_ray.algorithms.tdmpc2.planner import MPPIPlanner
from bidirpen_ray.algorithms.tdmpc2.world_model import WorldModel, WorldModelSizes

from .common import Section, learner_group

#: Hansen et al.'s gradient clip, per optimizer (``TDMPC2Config.grad_clip``).
GRAD_CLIP = 20.0


class PlainTDMPC2:
    """One TD-MPC2 update as ``TDMPC2TorchLearner`` computes it, in plain PyTorch."""

    def __init__(self, model: WorldModel, settings: Any, discount: float, alpha: float) -> None:
        self.model, self.settings, self.alpha = model, settings, alpha
        self.coefficients = LossCoefficients.of(settings, discount=discount)
        self.scale = RunningScale(settings.tau)
        encoder = list(model.encoder.parameters())
        policy = list(model.policy.parameters())
        mine = {id(p) for p in encoder + policy}
        rest = [p for p in model.parameters() if p.requires_grad and id(p) not in mine]
        lr = settings.lr
        self.groups = [
            (encoder, torch.optim.Adam(encoder, lr=lr * settings.enc_lr_scale, eps=1e-8)),
            (rest, torch.optim.Adam(rest, lr=lr, eps=1e-8)),
            (policy, torch.optim.Adam(policy, lr=lr, eps=1e-5)),
        ]

    def update(self, batch: SubTrajectories) -> None:
        loss = world_model_loss(self.model, batch, self.coefficients)
        pi_loss = policy_prior_loss(
            self.model, loss.latents, self.scale, self.coefficients, self.alpha
        )
        for _, optimizer in self.groups:
            optimizer.zero_grad(set_to_none=True)
        (loss.total + pi_loss).backward()
        for params, optimizer in self.groups:
            torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP)
            optimizer.step()
        self.model.soft_update_target(self.settings.tau)


def numpy_windows(batch: SubTrajectories) -> dict[str, np.ndarray]:
    """The time-first batch as the batch-first numpy columns the learner is fed."""
    from bidirpen_ray.algorithms.tdmpc2.torch.tdmpc2_torch_learner import (
        ACTIONS,
        DIRECTION,
        OBS,
        REWARDS,
        TERMINATED,
    )

    n = batch.obs.shape[1]
    direction = batch.direction if batch.direction is not None else torch.zeros(n, dtype=torch.long)
    return {
        OBS: batch.obs.transpose(0, 1).numpy().copy(),
        ACTIONS: batch.actions.transpose(0, 1).numpy().copy(),
        REWARDS: batch.rewards[..., 0].transpose(0, 1).numpy().copy(),
        TERMINATED: batch.terminated[..., 0].transpose(0, 1).numpy().copy(),
        DIRECTION: direction.numpy().astype(np.int64),
    }


def sections(exp: Any, obs_space: Any, act_space: Any, args: Any) -> list[Section]:
    """The ``update`` and ``plan`` row groups of TD-MPC2."""
    from ray.rllib.core import DEFAULT_MODULE_ID
    from ray.rllib.core.columns import Columns
    from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch
    from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME

    config, group, learner = learner_group(exp, obs_space, act_space)
    settings = config.tdmpc2
    obs_dim, act_dim = int(obs_space.shape[0]), int(act_space.shape[0])
    size, directions = int(config.train_batch_size_per_learner), config.num_directions
    alpha = config.alpha if config.bidirectional else 1.0
    shape = argparse.Namespace(batch=size, obs_dim=obs_dim, act_dim=act_dim)
    batch = random_batch(shape, settings.horizon)  # bench_tdmpc2's random sub-trajectories
    if directions > 1:
        batch = batch._replace(direction=torch.randint(0, 2, (size,)))

    torch.manual_seed(0)
    sizes = WorldModelSizes.of(settings, obs_dim, act_dim, num_directions=directions)
    plain_model = WorldModel(sizes)
    updater = PlainTDMPC2(plain_model, settings, config.gamma, alpha)
    plain = Case("plain", lambda _: updater.update(batch))

    columns = numpy_windows(batch)
    feed = Feed(
        lambda: MultiAgentBatch({DEFAULT_MODULE_ID: SampleBatch(dict(columns))}, env_steps=size)
    )
    counter = {"env_steps": settings.seed_steps}

    def timesteps() -> dict[str, Any]:
        counter["env_steps"] += 1
        return {NUM_ENV_STEPS_SAMPLED_LIFETIME: counter["env_steps"]}

    ours = Case(
        "ours",
        lambda _: group.update(batch=feed.pop(), timesteps=timesteps()),
        feed.prepare,
    )
    update = Section(
        "update",
        plain,
        ours,
        info={
            "plain": "tdmpc2.losses + one backward + 3 Adam (plain PyTorch)",
            "ours": "LearnerGroup.update(batch=B windows)",
            "sizes": {
                "obs": obs_dim,
                "act": act_dim,
                "batch": size,
                "horizon": settings.horizon,
                "latent_dim": settings.latent_dim,
                "mlp_dim": settings.mlp_dim,
                "num_q": settings.num_q,
                "directions": directions,
            },
        },
    )

    obs = torch.randn(1, obs_dim)
    planner = MPPIPlanner(config.mppi_config, act_dim)
    plan_model = WorldModel(sizes).eval()
    warm: dict[str, Any] = {"mean": None}

    def plain_plan(_: int) -> None:
        with torch.no_grad():
            z = plan_model.encode(obs)
            warm["mean"] = planner.plan(plan_model, z, warm_start=warm["mean"], alpha=alpha).mean

    module = copy.deepcopy(learner.module[DEFAULT_MODULE_ID].unwrapped()).eval()
    module.planning.fill_(1.0)
    state = {"in": {k: v[None] for k, v in module.get_initial_state().items()}}

    def module_plan(_: int) -> None:
        out = module.forward_exploration({Columns.OBS: obs, Columns.STATE_IN: state["in"]})
        state["in"] = out[Columns.STATE_OUT]

    mppi = config.mppi_config
    plan = Section(
        "plan",
        Case("plain", plain_plan),
        Case("ours", module_plan),
        info={
            "plain": "MPPIPlanner.plan (one env, warm-started)",
            "ours": "module.forward_exploration (one env)",
            "sizes": {
                "horizon": mppi.horizon,
                "iterations": mppi.iterations,
                "num_samples": mppi.num_samples,
                "num_elites": mppi.num_elites,
                "num_pi_trajs": mppi.num_pi_trajs,
            },
        },
    )
    return [update, plan]
