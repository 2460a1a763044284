"""TD-MPC2 on CPU: MPPI planning latency per env step and world-model update rate.

The figures of docs/benchmarks.md "TD-MPC2": TD-MPC2's planning latency per env step (the goal:
<= 20 ms at the default size) and its training rate. Measured here on the sizes of a PushCube-v1
state run (``--obs-dim`` 35, ``--act-dim`` 8: ``pd_joint_delta_pos``) with the Ray-free parts
of ``bidirpen_ray/algorithms/tdmpc2`` (world model, losses, :class:`MPPIPlanner`):

* ``plan``: wall ms per planning call for one env (what an env step waits for), for the
  project's small model and MPPI defaults, for Hansen et al.'s MPPI (512 samples, 64 elites,
  24 policy trajectories) on the small model, and for Hansen et al.'s 5M model with their MPPI.
  Median over ``--rounds`` rounds of ``--calls`` calls, warm-started as in an episode.
* ``update``: gradient updates per second (world-model loss + policy-prior loss, two Adam
  steps and the target EMA, as one TD-MPC2 update) at ``--batch`` sub-trajectories of horizon
  3, for both model sizes.

Timing is wall clock on ``--threads`` torch threads (default 1).

    python scripts/bench_tdmpc2.py
    python scripts/bench_tdmpc2.py --section plan --calls 200
"""

from __future__ import annotations

import argparse
import functools
import logging
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

from bidirpen_ray.algorithms.tdmpc2.losses import (
    LossCoefficients,
    RunningScale,
    SubTrajectories,
    policy_prior_loss,
    world_model_loss,
)
from bidirpen_ray.algorithms.tdmpc2.planner import MPPIConfig, MPPIPlanner
from bidirpen_ray.algorithms.tdmpc2.world_model import WorldModel, WorldModelSizes
from bidirpen_ray.config.schema import AlgorithmSettings, TDMPC2Settings

logger = logging.getLogger("bench_tdmpc2")

#: Hansen et al.'s 5M-parameter model.
HANSEN_SIZES = {"latent_dim": 512, "enc_dim": 256, "mlp_dim": 512}
#: Hansen et al.'s MPPI.
HANSEN_MPPI = {"iterations": 6, "num_samples": 512, "num_elites": 64, "num_pi_trajs": 24}
#: The project's discount γ (``algorithm.gamma``): the planner's and the TD targets'.
DISCOUNT = AlgorithmSettings().gamma


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", choices=["plan", "update", "all"], default="all")
    parser.add_argument("--obs-dim", type=int, default=35)
    parser.add_argument("--act-dim", type=int, default=8)
    parser.add_argument("--calls", type=int, default=100, help="Planning calls per round.")
    parser.add_argument("--updates", type=int, default=30, help="Updates per round.")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    return parser.parse_args()


def parameters(model: torch.nn.Module) -> float:
    """Millions of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad) / 1e6


def median_seconds(fn: Callable[[], None], rounds: int) -> float:
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def plan_episode(model: WorldModel, planner: MPPIPlanner, obs: torch.Tensor, calls: int) -> None:
    """``calls`` planning calls, each warm-started from the one before (as in an episode)."""
    mean = None
    with torch.no_grad():
        for _ in range(calls):
            mean = planner.plan(model, model.encode(obs), warm_start=mean).mean


def bench_plan(args: argparse.Namespace) -> None:
    cases: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
        ("small model, project MPPI", {}, {}),
        ("small model, 6 MPPI iterations", {}, {"iterations": 6}),
        ("small model, Hansen MPPI", {}, HANSEN_MPPI),
        ("Hansen 5M model, Hansen MPPI", HANSEN_SIZES, HANSEN_MPPI),
    ]
    print(f"plan: one env, {args.threads} thread(s), median of {args.rounds} x {args.calls} calls")
    for name, sizes, mppi in cases:
        torch.manual_seed(0)
        settings = TDMPC2Settings(**sizes, **mppi)
        model = WorldModel(WorldModelSizes.of(settings, args.obs_dim, args.act_dim)).eval()
        config = MPPIConfig.of(settings, discount=DISCOUNT)
        planner = MPPIPlanner(config, args.act_dim)
        episode = functools.partial(
            plan_episode, model, planner, torch.randn(1, args.obs_dim), args.calls
        )
        episode()  # warm-up
        ms = 1000 * median_seconds(episode, args.rounds) / args.calls
        print(
            f"  {name:32s} {ms:7.2f} ms/step  ({parameters(model):.2f} M parameters; "
            f"H {config.horizon}, {config.iterations} iterations, {config.num_samples} samples, "
            f"{config.num_elites} elites, {config.num_pi_trajs} policy trajectories)"
        )


def random_batch(args: argparse.Namespace, horizon: int) -> SubTrajectories:
    g = torch.Generator().manual_seed(0)
    return SubTrajectories(
        torch.randn(horizon + 1, args.batch, args.obs_dim, generator=g),
        torch.rand(horizon, args.batch, args.act_dim, generator=g) * 2 - 1,
        torch.rand(horizon, args.batch, 1, generator=g),
        torch.zeros(horizon, args.batch, 1),
    )


class Updater:
    """One TD-MPC2 update as the learner makes it: the world-model loss and an Adam step
    (gradient norm clipped at 20), the policy-prior loss and its own Adam step, the target EMA."""

    def __init__(self, model: WorldModel, settings: TDMPC2Settings) -> None:
        self.model, self.settings = model, settings
        self.coefficients = LossCoefficients.of(settings, discount=DISCOUNT)
        self.scale = RunningScale(settings.tau)
        self.policy_params = list(model.policy.parameters())
        ids = {id(p) for p in self.policy_params}
        self.model_params = [p for p in model.parameters() if p.requires_grad and id(p) not in ids]
        self.model_opt = torch.optim.Adam(self.model_params, lr=settings.lr)
        self.policy_opt = torch.optim.Adam(self.policy_params, lr=settings.lr, eps=1e-5)

    def __call__(self, batch: SubTrajectories, n: int) -> None:
        for _ in range(n):
            loss = world_model_loss(self.model, batch, self.coefficients)
            self.model_opt.zero_grad(set_to_none=True)
            loss.total.backward()
            torch.nn.utils.clip_grad_norm_(self.model_params, 20.0)
            self.model_opt.step()
            pi_loss = policy_prior_loss(
                self.model, loss.latents, self.scale, self.coefficients, 1.0
            )
            self.policy_opt.zero_grad(set_to_none=True)
            pi_loss.backward()
            torch.nn.utils.clip_grad_norm_(self.policy_params, 20.0)
            self.policy_opt.step()
            self.model.soft_update_target(self.settings.tau)


def bench_update(args: argparse.Namespace) -> None:
    horizon = TDMPC2Settings().horizon
    print(f"update: batch {args.batch}, horizon {horizon}, {args.threads} thread(s)")
    batch = random_batch(args, horizon)
    for name, sizes in (("small model", {}), ("Hansen 5M model", HANSEN_SIZES)):
        torch.manual_seed(0)
        settings = TDMPC2Settings(**sizes)
        model = WorldModel(WorldModelSizes.of(settings, args.obs_dim, args.act_dim))
        run = functools.partial(Updater(model, settings), batch, args.updates)
        run()  # warm-up
        rate = args.updates / median_seconds(run, args.rounds)
        print(f"  {name:32s} {rate:7.1f} updates/s  ({parameters(model):.2f} M parameters)")


def main() -> None:
    args = parse_args()
    logging.basicConfig(level=logging.INFO)
    torch.set_num_threads(args.threads)
    if args.section in ("plan", "all"):
        bench_plan(args)
    if args.section in ("update", "all"):
        bench_update(args)


if __name__ == "__main__":
    main()
