"""Command-line options every SAC/RLPD update benchmark shares, its start-up and JSON output."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from typing import Any

import torch

from .learners import LEARNERS
from .nets import Sizes
from .plain import self_check
from .timing import CLOCK, CLOCKS, cpu_model

logger = logging.getLogger("sac_bench")


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """E values, timing (updates per block, warm-up, rounds, clock), sizes and ``--json``."""
    parser.add_argument("--ensemble", type=int, nargs="+", default=[2, 10], help="E values")
    parser.add_argument("--updates", type=int, default=8, help="updates per timed block")
    parser.add_argument(
        "--clock", choices=sorted(CLOCKS), default="cpu", help="process CPU time or wall time"
    )
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--obs-dim", type=int, default=42)
    parser.add_argument("--act-dim", type=int, default=8)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
    parser.add_argument("--json", metavar="PATH", help="also write every number here")


def add_learner_args(parser: argparse.ArgumentParser) -> None:
    """Which RLlib learner, and how it is built and called (see :mod:`sac_bench.learners`)."""
    parser.add_argument("--learner", choices=LEARNERS, default="bidir_rlpd")
    parser.add_argument(
        "--rlpd-actor-freq",
        type=int,
        help="bidir_rlpd: actor every k-th update (default: the config's actor_update_every)",
    )
    parser.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides (bidir_*)"
    )
    parser.add_argument(
        "--steps-per-call",
        type=int,
        default=2,
        help="bidir_rlpd: gradient steps per LearnerGroup.update call (UTD x env steps per "
        "training step; 2 = tune_configs/pickcube_rlpd.yaml's 0.5 x 4 envs)",
    )
    parser.add_argument(
        "--no-nan-check",
        action="store_true",
        help="build the learner with torch_skip_nan_gradients=True (no isfinite checks)",
    )


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``parser.error`` on a count that must be positive (or, ``--warmup``, non-negative)."""
    positive = {
        "--updates": args.updates,
        "--rounds": args.rounds,
        "--obs-dim": args.obs_dim,
        "--act-dim": args.act_dim,
        "--batch": args.batch,
    }
    if hasattr(args, "steps_per_call"):
        positive["--steps-per-call"] = args.steps_per_call
    for flag, value in positive.items():
        if value < 1:
            parser.error(f"{flag} must be >= 1, got {value}")
    if args.warmup < 0:
        parser.error(f"--warmup must be >= 0, got {args.warmup}")
    freq = getattr(args, "rlpd_actor_freq", None)
    if freq is not None and freq < 1:
        parser.error(f"--rlpd-actor-freq must be >= 1, got {freq}")
    if any(e < 1 for e in args.ensemble) or any(h < 1 for h in args.hidden):
        parser.error("--ensemble and --hidden values must be >= 1")


def setup(args: argparse.Namespace) -> Sizes:
    """Logging, one torch thread, the clock of ``--clock``; the sizes of the options."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("ray").setLevel(logging.ERROR)
    torch.set_num_threads(1)
    CLOCK.use(args.clock)
    return Sizes(obs=args.obs_dim, act=args.act_dim, batch=args.batch, hidden=tuple(args.hidden))


def start(args: argparse.Namespace) -> tuple[Sizes, dict[str, Any]]:
    """:func:`setup`, the plain update's self-check, and the machine line; the results so far."""
    sizes = setup(args)
    self_check(sizes)
    results: dict[str, Any] = {
        "machine": cpu_model(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "sizes": dataclasses.asdict(sizes),
        "args": {k: v for k, v in vars(args).items() if k != "compile_probe"},
    }
    logger.info(
        "%s, torch %s, %d torch thread",
        results["machine"],
        torch.__version__,
        torch.get_num_threads(),
    )
    return sizes, results


def write_json(args: argparse.Namespace, results: dict[str, Any]) -> None:
    """Write ``results`` to ``--json`` when given."""
    if args.json:
        with open(args.json, "w", encoding="utf-8") as out:
            json.dump(results, out, indent=2, default=str)
