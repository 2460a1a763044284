"""Diffusion Policy at ``pushcube_dp.yaml``'s sizes: the update and the DDIM sampling loop.

* update (b): the package's Ray-free pieces -- the ``ConditionalUnet1D`` (``unet1d.py``), the
  ``NoiseSchedule`` (``noise_schedule.py``), ``diffusion_policy_loss`` (``losses.py``, with the
  learner's penalty spec) -- on a ready batch: normalise, t ~ U, ε ~ N, x_t, ε̂, loss, backward,
  AdamW (β = (0.95, 0.999)), then the EMA step (``update_ema``/``ema_decay``);
* update (c): ``LearnerGroup.update(data_iterators=[Ray Data iterator], num_iters=n,
  minibatch_size=B, ...)``, the call of :meth:`~bidirpen_ray.algorithms.diffusion_policy.
  diffusion_policy.DiffusionPolicy.training_step` (n: ``gradient_steps_per_iteration``, or
  ``--dp-iters``), the iterator kept between calls as the algorithm keeps it;
* ddim (b): ``NoiseSchedule.ddim_sample`` with the EMA net for one env's chunk;
* ddim (c): the RL module's ``forward_exploration`` at an episode's first step (empty queue: it
  samples a chunk), on a copy of the learner's module.
"""

from __future__ import annotations

import argparse
import copy
from typing import Any

import torch
from bench_dp import random_windows
from sac_bench.timing import Case

from bidirpen_ray.algorithms.diffusion_policy.losses import (
    NoisePrediction,
    Windows,
    diffusion_policy_loss,
)
from bidirpen_ray.algorithms.diffusion_policy.noise_schedule import NoiseSchedule
from bidirpen_ray.algorithms.diffusion_policy.unet1d import ConditionalUnet1D
from bidirpen_ray.algorithms.diffusion_policy.windows import WINDOW_COLUMNS

from .common import Section, learner_group

#: Windows in the Ray Data training set (PushCube's 90 demos give some 7000).
DATASET_WINDOWS = 8192


class PlainDecoder:
    """What the off-reference term asks of the model: the schedule and the action map."""

    def __init__(self, schedule: NoiseSchedule, low: torch.Tensor, high: torch.Tensor) -> None:
        self.schedule, self.low, self.high = schedule, low, high

    def denormalized_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return self.low + (actions + 1) / 2 * (self.high - self.low)


def sections(exp: Any, obs_space: Any, act_space: Any, args: Any) -> list[Section]:
    """The ``update`` and ``ddim`` row groups of Diffusion Policy (starts a local Ray)."""
    import ray
    from ray.rllib.core import DEFAULT_MODULE_ID
    from ray.rllib.core.columns import Columns
    from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME

    from bidirpen_ray.algorithms.diffusion_policy.diffusion_policy import (
        SHUFFLE_BUFFER_MAX,
        windows_dataset,
    )
    from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_learner import (
        DATASET_VERSION_KWARG,
    )
    from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module import (
        ema_decay,
        to_unit_box,
        update_ema,
    )

    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    config, group, learner = learner_group(exp, obs_space, act_space)
    dp = config.dp
    obs_dim, act_dim = int(obs_space.shape[0]), int(act_space.shape[0])
    size = int(config.train_batch_size_per_learner)
    shape = argparse.Namespace(obs_dim=obs_dim, act_dim=act_dim)
    windows = random_windows(max(DATASET_WINDOWS, 4 * size), config, shape)  # bench_dp's

    torch.manual_seed(0)
    net = ConditionalUnet1D(
        act_dim,
        dp.obs_horizon * obs_dim,
        down_dims=tuple(dp.down_dims),
        step_embed_dim=dp.step_embed_dim,
        kernel_size=dp.kernel_size,
        n_groups=dp.n_groups,
    )
    ema = copy.deepcopy(net).requires_grad_(False)
    optimizer = torch.optim.AdamW(
        net.parameters(), lr=config.lr, betas=(0.95, 0.999), weight_decay=dp.weight_decay
    )
    schedule = NoiseSchedule(dp.num_diffusion_steps)
    a_low = torch.as_tensor(act_space.low, dtype=torch.float32).reshape(-1)
    a_high = torch.as_tensor(act_space.high, dtype=torch.float32).reshape(-1)
    o_low, o_high = -torch.ones(obs_dim), torch.ones(obs_dim)
    decoder = PlainDecoder(schedule, a_low, a_high)
    ready = Windows(*(torch.as_tensor(windows[c][:size]) for c in WINDOW_COLUMNS))
    steps = {"n": 0}

    def plain_update(_: int) -> None:
        x0 = to_unit_box(ready.actions, a_low, a_high)
        cond = to_unit_box(ready.obs, o_low, o_high).reshape(size, -1)
        t = torch.randint(0, schedule.num_steps, (size,))
        noise = torch.randn_like(x0)
        x_t = schedule.add_noise(x0, noise, t)
        prediction = NoisePrediction(noise, net(x_t, t, cond), x_t, t)
        loss = diffusion_policy_loss(
            decoder, prediction, ready, learner.penalty, temperature=dp.aux_temperature
        )
        optimizer.zero_grad(set_to_none=True)
        loss.total.backward()
        optimizer.step()
        steps["n"] += 1
        update_ema(ema, net, ema_decay(steps["n"], dp.ema_power))

    dataset = windows_dataset(windows).materialize()
    iterators = [dataset.iterator()]
    shuffle = min(dataset.count(), SHUFFLE_BUFFER_MAX)
    iters = args.dp_iters or dp.gradient_steps_per_iteration

    live = learner.module[DEFAULT_MODULE_ID].unwrapped()

    def group_update(num_iters: int) -> None:
        before = int(live.ema_updates)
        group.update(
            data_iterators=iterators,
            timesteps={NUM_ENV_STEPS_SAMPLED_LIFETIME: 0},
            num_iters=num_iters,
            minibatch_size=size,
            drop_last=True,
            local_shuffle_buffer_size=shuffle,
            **{DATASET_VERSION_KWARG: 1},
        )
        if int(live.ema_updates) - before != num_iters:  # RLlib fixes num_iters per iterator
            raise RuntimeError(
                f"LearnerGroup.update(num_iters={num_iters}) took "
                f"{int(live.ema_updates) - before} gradient steps"
            )

    def probe(_: int) -> None:
        # RLlib keeps the num_iters of the call that made its iterator: drop it after the probe.
        group_update(2)
        learner.release_data_iterator()

    update = Section(
        "update",
        Case("plain", plain_update),
        Case("ours", lambda _: group_update(iters), steps_per_call=iters),
        ours_probe=Case("ours probe", probe, steps_per_call=2),
        info={
            "plain": "UNet + diffusion_policy_loss + AdamW + EMA (plain PyTorch)",
            "ours": f"LearnerGroup.update(Ray Data, num_iters={iters})",
            "sizes": {
                "obs": obs_dim,
                "act": act_dim,
                "batch": size,
                "obs_horizon": dp.obs_horizon,
                "prediction_horizon": dp.prediction_horizon,
                "down_dims": list(dp.down_dims),
                "updates_per_call": iters,
                "penalty_term": learner.penalty is not None and learner.penalty.rho > 0,
            },
        },
        close=learner.release_data_iterator,
    )

    history = torch.randn(1, dp.obs_horizon, obs_dim)
    sampler = torch.Generator().manual_seed(0)

    def plain_ddim(_: int) -> None:
        cond = to_unit_box(history, o_low, o_high).reshape(1, -1)
        chunk = schedule.ddim_sample(
            lambda x, t: ema(x, t, cond),
            (1, dp.prediction_horizon, act_dim),
            dp.num_inference_steps,
            generator=sampler,
        )
        decoder.denormalized_actions(chunk).clamp(-1, 1)

    module = copy.deepcopy(learner.module[DEFAULT_MODULE_ID].unwrapped()).eval()
    first = {k: v[None] for k, v in module.get_initial_state().items()}
    obs = history[:, -1]

    def module_ddim(_: int) -> None:
        module.forward_exploration({Columns.OBS: obs, Columns.STATE_IN: first})

    ddim = Section(
        "ddim",
        Case("plain", plain_ddim),
        Case("ours", module_ddim),
        info={
            "plain": "NoiseSchedule.ddim_sample (EMA net, one env)",
            "ours": "module.forward_exploration (new chunk)",
            "sizes": {"inference_steps": dp.num_inference_steps, "chunk": dp.prediction_horizon},
        },
    )
    return [update, ddim]
