"""Our SAC/RLPD learner's gradient steps per second on CPU, against the plain-PyTorch update.

The learner named by ``--learner`` (:mod:`sac_bench.learners`: ``stock_sac``, RLlib's own
``SACConfig``; ``bidir_sac`` and ``bidir_rlpd``, ours via the project's config path) against the
plain update (:func:`sac_bench.plain.sac_update`) on *a copy of its own networks*, so the sizes
are identical by construction; the plain loss mirrors the learner's (twin-Q Huber with entropy
backup for the SAC learners, RLPD's for ``bidir_rlpd``). By layer:

* ``update(batch=torch)``: ``Learner.update(batch=...)`` on a ready torch batch (the cheapest
  legal call: no conversion, no connector), then ``update(batch=numpy)`` on a numpy batch;
* the call our training loop makes: ``Learner.update(episodes=...)`` and
  ``LearnerGroup.update(episodes=...)`` for the SAC learners (RLlib's learner connector on
  replayed one-step episodes), ``LearnerGroup.update(batch=<n·B transition columns>,
  minibatch_size=B)`` for BidirRLPD (``--steps-per-call`` n).

Then an instrumented run of that call splits one gradient step into RLlib's phases (exclusive
ms, :mod:`sac_bench.breakdown`), next to the plain update's phases, and times RLlib's
``isfinite`` gradient checks and its ``state_dict`` Polyak against one ``torch._foreach_lerp_``.

Rates are gradient steps per second on one torch thread by process CPU time (``--clock cpu``,
default), medians over ``--rounds`` alternating rounds; ratios are medians of within-round
ratios. BidirRLPD runs once per E of ``--ensemble`` (the SAC learners have their twin Q);
``--rlpd-actor-freq`` sets ``algorithm.rlpd.actor_update_every``, ``--set KEY=VALUE`` adds config
overrides, ``--no-nan-check`` builds the learner with ``torch_skip_nan_gradients=True``.

Usage:
    python scripts/bench_sac_learner.py [--learner bidir_rlpd] [--ensemble 2 10] [--no-nan-check]
        [--updates 8] [--warmup 3] [--rounds 5] [--json out.json]
    python scripts/bench_sac_learner.py --learner stock_sac    # and bidir_sac
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import statistics
import sys
from collections.abc import Sequence
from typing import Any

from sac_bench import cli
from sac_bench.breakdown import PHASES, plain_phases, rllib_breakdown, side_by_side
from sac_bench.learners import (
    ReplaySource,
    RLlibLearner,
    build_learner,
    one_batch,
    param_counts,
    plain_for,
    training_call,
)
from sac_bench.nets import Sizes
from sac_bench.plain import random_batch, sac_update
from sac_bench.timing import Case, Feed, alternate, ratio

logger = logging.getLogger("bench_sac_learner")


def rllib_cases(rl: RLlibLearner, sizes: Sizes, steps: int) -> tuple[list[Case], dict[str, Any]]:
    """The plain update and RLlib's layers down to our training path's call."""
    plain = plain_for(rl, sizes)
    batch = random_batch(sizes)
    source = ReplaySource(sizes, rl.plain.gamma, rl.columns_kwargs)
    as_torch, as_numpy = one_batch(rl, source)
    learner = rl.learner
    cases = [
        Case("plain", lambda step: sac_update(plain, batch, step)),
        Case(
            "update(batch=torch)",
            lambda _: learner.update(batch=as_torch, timesteps=rl.timesteps()),
        ),
        Case(
            "update(batch=numpy)",
            lambda _: learner.update(batch=as_numpy, timesteps=rl.timesteps()),
        ),
    ]
    if rl.columns_kwargs is None:
        feed = Feed(source.episodes)
        cases.append(
            Case(
                "update(episodes)",
                lambda _: learner.update(episodes=feed.pop(), timesteps=rl.timesteps()),
                feed.prepare,
            )
        )
    cases.append(training_call(rl, source, steps))
    info = {
        "plain_spec": dataclasses.asdict(rl.plain),
        "source": source,
        "plain": plain,
        "batch": batch,
    }
    return cases, info


def section_rllib(sizes: Sizes, args: argparse.Namespace) -> list[dict[str, Any]]:
    """:func:`rllib_vs_plain` for ``--learner``: once per E of ``--ensemble`` for BidirRLPD,
    once for the twin-Q SAC learners."""
    ensembles = args.ensemble if args.learner == "bidir_rlpd" else [2]
    return [rllib_vs_plain(sizes, args, E) for E in ensembles]


def rllib_vs_plain(sizes: Sizes, args: argparse.Namespace, ensemble: int) -> dict[str, Any]:
    """Our learner (``--learner``) vs the plain update on the same nets; layers and breakdown."""
    rl = build_learner(args.learner, sizes, args, ensemble)
    cases, info = rllib_cases(rl, sizes, args.steps_per_call)
    rates = alternate(cases, warmup=args.warmup, updates=args.updates, rounds=args.rounds)
    rows: list[dict[str, Any]] = [
        {
            "case": c.name,
            "steps_per_s": statistics.median(rates[c.name]),
            "ratio_to_plain": ratio(rates, c.name, "plain"),
        }
        for c in cases
    ]
    breakdown = rllib_breakdown(rl, cases[-1], args.updates, args.warmup)
    plain_ms = plain_phases(info["plain"], info["batch"], args.updates)
    table = side_by_side(breakdown, plain_ms)
    shown = ("ensemble", "subset", "layer_norm", "critic_loss", "actor_q", "backup_entropy")
    logger.info("")
    logger.info(
        "%s (%s) vs the plain update on a copy of its own networks, %s, actor every %d",
        args.learner,
        type(rl.learner).__name__,
        {k: v for k, v in info["plain_spec"].items() if k in shown},
        rl.plain.actor_update_freq,
    )
    logger.info("trained parameters per module part: %s", param_counts(rl))
    logger.info("%-26s %10s %10s %9s", "case", "steps/s", "ms/step", "/ plain")
    for row in rows:
        rate = row["steps_per_s"]
        logger.info(
            "%-26s %10.2f %10.1f %9.3f", row["case"], rate, 1000 / rate, row["ratio_to_plain"]
        )
    logger.info("")
    logger.info(
        "one gradient step of %s, phase by phase (ms, exclusive; instrumented runs of both):",
        cases[-1].name,
    )
    logger.info("%-44s %9s %9s", "phase", "RLlib", "plain")
    for row in table:
        logger.info("%-44s %9.2f %9.2f", row["phase"], row["rllib_ms"], row["plain_ms"])
    logger.info("RLlib calls, inclusive ms per gradient step:")
    for key, label in PHASES:
        if key in breakdown["inclusive"]:
            logger.info("  %-46s %8.2f", label, breakdown["inclusive"][key])
    logger.info(
        "  %-46s %8.2f", "RLlib per-tensor isfinite checks (standalone)", breakdown["isfinite"]
    )
    logger.info("  %-46s %8.2f", "Polyak as one _foreach_lerp_ (standalone)", breakdown["lerp"])
    logger.info(
        "  %-46s %8.2f",
        "RLlib update_target_network calls per step",
        breakdown["target_syncs_per_step"],
    )
    return {
        "learner": args.learner,
        "learner_class": type(rl.learner).__name__,
        "rows": rows,
        "side_by_side_ms": table,
        "rllib_breakdown_ms": breakdown,
        "plain_phases_ms": plain_ms,
        "param_counts": param_counts(rl),
        "plain_spec": info["plain_spec"],
    }


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    cli.add_learner_args(parser)
    cli.add_common_args(parser)
    args = parser.parse_args(argv)
    cli.check_args(parser, args)
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    sizes, results = cli.start(args)
    try:
        results["rllib"] = section_rllib(sizes, args)
    except ValueError as err:
        logger.error("error: %s", err)
        return 2
    cli.write_json(args, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
