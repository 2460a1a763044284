"""Diffusion Policy on CPU: training steps per second and inference latency per action chunk.

The figures of docs/benchmarks.md "Diffusion Policy": Diffusion Policy's training iterations/s and
inference latency per chunk. Measured here on the sizes of a PickCube-v1 state run
(``--obs-dim`` 42, ``--act-dim`` 4: ``pd_ee_delta_pos``), the project's defaults otherwise
(``bidirpen_ray/config/schema.py``, ``algorithm.dp``):

* ``train``: gradient steps per second, three ways, alternating within each of ``--rounds``
  rounds: a plain-PyTorch DDPM step written here (the CleanRL way: one function,
  :func:`plain_step`, on a copy of the learner's own UNet: t ~ U, ε ~ N, x_t, MSE, AdamW, EMA
  lerp); RLlib's ``Learner.update(batch=...)`` of our learner on a ready torch batch; and the call
  the training loop makes, ``LearnerGroup.update(data_iterators=[Ray Data iterator],
  num_iters=n)``. Rates are medians over rounds; ratios are medians of within-round ratios.
* ``profile``: ``torch.profiler`` over ``--steps`` plain steps: the share of self CPU time of
  the convolutions (forward, backward), Mish, GroupNorm and the optimizer step, and the top ops.
* ``inference``: wall ms per sampled chunk (DDIM on the EMA net, batch of one env) for each
  ``--inference-steps``, and per env step (a chunk serves ``action_horizon`` steps).

Timing is wall clock on ``--threads`` torch threads (default 1: on a 2-core machine with
anything else running, two OpenMP threads make these small convolutions far slower).

    python scripts/bench_dp.py                      # both sections, project defaults
    python scripts/bench_dp.py --down-dims 64 128 256 --batch 256 --section train
"""

from __future__ import annotations

import argparse
import copy
import logging
import os
import statistics
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from bidirpen_ray.algorithms.diffusion_policy.builder import diffusion_policy_config
from bidirpen_ray.algorithms.diffusion_policy.diffusion_policy import (
    DiffusionPolicyConfig,
    windows_dataset,
)
from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module import (
    ema_decay,
    update_ema,
)
from bidirpen_ray.algorithms.diffusion_policy.windows import (
    ACTIONS,
    HAS_REFERENCE,
    IS_DEMO,
    OBS,
    REFERENCE_ACTIONS,
    WEIGHTS,
)
from bidirpen_ray.config.loader import load_config
from bidirpen_ray.config.schema import DiffusionPolicySettings

logger = logging.getLogger("bench_dp")


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--section", choices=("train", "inference", "profile", "all"), default="all"
    )
    parser.add_argument("--obs-dim", type=int, default=42)
    parser.add_argument("--act-dim", type=int, default=4)
    parser.add_argument("--down-dims", type=int, nargs="+", default=None)
    parser.add_argument("--batch", type=int, default=None)
    parser.add_argument("--steps", type=int, default=20, help="Gradient steps per timed block.")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--inference-steps", type=int, nargs="+", default=[1, 5, 10, 20, 100])
    parser.add_argument("--chunks", type=int, default=20, help="Chunks per latency estimate.")
    parser.add_argument("--threads", type=int, default=1)
    return parser.parse_args()


def dp_config(args: argparse.Namespace) -> DiffusionPolicyConfig:
    """Our algorithm config at the project's defaults, with the bench's overrides."""
    overrides = ["env.name=PickCube-v1", "algorithm.name=dp", "tracking.enabled=false"]
    if args.down_dims:
        overrides.append(f"algorithm.dp.down_dims={list(args.down_dims)}")
    if args.batch:
        overrides.append(f"algorithm.dp.batch_size={args.batch}")
    exp = load_config(None, overrides)
    # The builder the training runs use; its demo spec is never read (no algorithm is built).
    config = diffusion_policy_config(exp)
    obs_space = gym.spaces.Box(-np.inf, np.inf, (args.obs_dim,), np.float32)
    act_space = gym.spaces.Box(-1.0, 1.0, (args.act_dim,), np.float32)
    config.environment(observation_space=obs_space, action_space=act_space)
    config.learners(num_learners=0)
    return config


def random_windows(n: int, config: DiffusionPolicyConfig, args: argparse.Namespace) -> dict:
    rng = np.random.default_rng(0)
    shape_a = (n, config.dp.prediction_horizon, args.act_dim)
    return {
        OBS: rng.standard_normal((n, config.dp.obs_horizon, args.obs_dim)).astype(np.float32),
        ACTIONS: rng.uniform(-1, 1, shape_a).astype(np.float32),
        REFERENCE_ACTIONS: np.zeros(shape_a, np.float32),
        HAS_REFERENCE: np.zeros(n, np.float32),
        WEIGHTS: np.ones(n, np.float32),
        IS_DEMO: np.ones(n, np.float32),
    }


def plain_step(
    net: torch.nn.Module,
    ema: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    alphas_cumprod: torch.Tensor,
    obs: torch.Tensor,
    actions: torch.Tensor,
    step: int,
    ema_power: float,
) -> float:
    """One DDPM ε-prediction step on a batch, then the EMA (plain PyTorch)."""
    t = torch.randint(0, len(alphas_cumprod), (len(actions),))
    noise = torch.randn_like(actions)
    abar = alphas_cumprod[t].reshape(-1, 1, 1)
    x_t = abar.sqrt() * actions + (1 - abar).sqrt() * noise
    loss = ((net(x_t, t, obs.flatten(1)) - noise) ** 2).mean()
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    update_ema(ema, net, ema_decay(step, ema_power))
    return float(loss.detach())


def timed(fn: Any) -> float:
    tick = time.perf_counter()
    fn()
    return time.perf_counter() - tick


def bench_train(args: argparse.Namespace, config: DiffusionPolicyConfig) -> None:
    import ray
    from ray.rllib.core import DEFAULT_MODULE_ID
    from ray.rllib.core.columns import Columns
    from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    group = config.build_learner_group()
    learner = group._learner
    module = learner.module[DEFAULT_MODULE_ID].unwrapped()
    batch_size = config.train_batch_size_per_learner
    windows = random_windows(max(4096, 4 * batch_size), config, args)
    dataset = windows_dataset(windows).materialize()

    net = copy.deepcopy(module.noise_net)
    ema = copy.deepcopy(net).requires_grad_(False)
    optimizer = torch.optim.AdamW(
        net.parameters(), lr=config.lr, betas=(0.95, 0.999), weight_decay=config.dp.weight_decay
    )
    abar = module.schedule.alphas_cumprod.to(torch.float32)
    obs = torch.as_tensor(windows[OBS][:batch_size])
    actions = torch.as_tensor(windows[ACTIONS][:batch_size])
    torch_batch = {
        Columns.OBS: obs,
        Columns.ACTIONS: actions,
        **{
            c: torch.as_tensor(windows[c][:batch_size])
            for c in (REFERENCE_ACTIONS, HAS_REFERENCE, WEIGHTS, IS_DEMO)
        },
    }
    ready = MultiAgentBatch({DEFAULT_MODULE_ID: SampleBatch(torch_batch)}, env_steps=batch_size)
    counter = {"step": 0}

    def plain() -> None:
        for _ in range(args.steps):
            counter["step"] += 1
            plain_step(
                net, ema, optimizer, abar, obs, actions, counter["step"], config.dp.ema_power
            )

    def learner_batch() -> None:
        for _ in range(args.steps):
            learner.update(batch=ready)

    def group_data() -> None:
        group.update(
            data_iterators=[dataset.iterator()],
            num_iters=args.steps,
            minibatch_size=batch_size,
            drop_last=True,
            local_shuffle_buffer_size=min(len(windows[OBS]), 50_000),
        )

    cases = {
        "plain PyTorch": plain,
        "Learner.update(batch)": learner_batch,
        "LearnerGroup.update(Ray Data)": group_data,
    }
    for fn in cases.values():  # warm-up
        fn()
    rates: dict[str, list[float]] = {name: [] for name in cases}
    names = list(cases)
    for r in range(args.rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        for name in order:
            rates[name].append(args.steps / timed(cases[name]))
    params = sum(p.numel() for p in net.parameters())
    print(
        f"train: obs {args.obs_dim} act {args.act_dim} down_dims {config.dp.down_dims} batch "
        f"{batch_size} ({params / 1e6:.2f} M parameters), {args.threads} thread(s), "
        f"{args.rounds} rounds of {args.steps} steps"
    )
    base = rates["plain PyTorch"]
    for name in names:
        ratio = statistics.median(a / b for a, b in zip(rates[name], base, strict=True))
        print(
            f"  {name:32s} {statistics.median(rates[name]):6.2f} steps/s  "
            f"({statistics.median(rates[name]) * batch_size:7.0f} windows/s)  ratio {ratio:.3f}"
        )
    learner.release_data_iterator()
    ray.shutdown()


#: Profile groups: name -> the op names counted in it (self time; the optimizer step by its
#: total, since its self time is only its Python part and the foreach ops are its children).
PROFILE_GROUPS = {
    "convolution forward": ("aten::mkldnn_convolution",),
    "convolution backward": ("aten::convolution_backward",),
    "Mish": ("aten::mish", "aten::mish_backward"),
    "GroupNorm": ("aten::native_group_norm", "aten::native_group_norm_backward"),
    "optimizer step": ("Optimizer.step#AdamW.step",),
}


def bench_profile(args: argparse.Namespace, config: DiffusionPolicyConfig) -> None:
    from torch.profiler import profile

    from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module import (
        DiffusionPolicyTorchRLModule,
    )

    module = DiffusionPolicyTorchRLModule(
        observation_space=config.observation_space,
        action_space=config.action_space,
        model_config=config._model_config_auto_includes,
    )
    net, ema = module.noise_net, module.ema_net
    optimizer = torch.optim.AdamW(
        net.parameters(), lr=config.lr, betas=(0.95, 0.999), weight_decay=config.dp.weight_decay
    )
    windows = random_windows(config.train_batch_size_per_learner, config, args)
    obs, actions = torch.as_tensor(windows[OBS]), torch.as_tensor(windows[ACTIONS])
    abar = module.schedule.alphas_cumprod.to(torch.float32)
    for step in range(3):
        plain_step(net, ema, optimizer, abar, obs, actions, step + 1, config.dp.ema_power)
    with profile() as prof:
        for step in range(args.steps):
            plain_step(net, ema, optimizer, abar, obs, actions, step + 4, config.dp.ema_power)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    print(
        f"profile: {args.steps} plain steps, batch {config.train_batch_size_per_learner}, "
        f"down_dims {config.dp.down_dims}, {args.threads} thread(s); share of self CPU time"
    )
    for group, keys in PROFILE_GROUPS.items():
        own = sum(
            (e.cpu_time_total if group == "optimizer step" else e.self_cpu_time_total)
            for e in events
            if e.key in keys
        )
        print(f"  {group:22s} {100 * own / total:5.1f} %")
    print(events.table(sort_by="self_cpu_time_total", row_limit=10))


def bench_inference(args: argparse.Namespace, config: DiffusionPolicyConfig) -> None:
    from bidirpen_ray.algorithms.diffusion_policy.torch.dp_torch_rl_module import (
        DP_SETTINGS_KEY,
        DiffusionPolicyTorchRLModule,
    )

    model_config = config._model_config_auto_includes
    print(
        f"inference: one env, chunk of {config.dp.prediction_horizon} x {args.act_dim}, "
        f"{config.dp.action_horizon} executed per chunk, {args.threads} thread(s)"
    )
    history = torch.randn(1, config.dp.obs_horizon, args.obs_dim)
    for steps in args.inference_steps:
        module = DiffusionPolicyTorchRLModule(
            observation_space=config.observation_space,
            action_space=config.action_space,
            model_config={
                **model_config,
                DP_SETTINGS_KEY: DiffusionPolicySettings.model_validate(
                    {**config.dp.model_dump(), "num_inference_steps": steps}
                ),
            },
        )
        module.sample_chunks(history)  # warm-up
        times = [timed(lambda m=module: m.sample_chunks(history)) for _ in range(args.chunks)]
        ms = 1000 * statistics.median(times)
        print(
            f"  DDIM {steps:3d} steps: {ms:7.1f} ms per chunk, "
            f"{ms / config.dp.action_horizon:6.2f} ms per env step"
        )


def main() -> None:
    args = parse_args()
    os.environ.setdefault("RAY_TMPDIR", "/tmp")
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)
    config = dp_config(args)
    if args.section in ("inference", "all"):
        bench_inference(args, config)
    if args.section in ("profile", "all"):
        bench_profile(args, config)
    if args.section in ("train", "all"):
        bench_train(args, config)


if __name__ == "__main__":
    main()
