"""Where a SAC/RLPD gradient step's CPU time goes: ``torch.profiler`` by op, group and phase.

``--profile plain`` (default) profiles the plain batched update (:func:`sac_bench.plain.sac_update`,
E = max(``--ensemble``), actor every step); ``--profile rllib`` profiles the training call of
``--learner`` (:func:`sac_bench.learners.training_call`: ``LearnerGroup.update``). Printed: the
top ``--top`` ops by self time, the shares of the groups matmul / LayerNorm / copies /
elementwise / Python, the labelled phases (inclusive time) and the matmul GFLOP/s.
``torch.profiler`` times ops by wall clock, so on a loaded machine the shares are the meaningful
part.

Usage:
    python scripts/bench_sac_profile.py --profile plain --ensemble 10 [--updates 8] [--top 15]
    python scripts/bench_sac_profile.py --profile rllib --learner bidir_rlpd --ensemble 10
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

from sac_bench import cli
from sac_bench.learners import ReplaySource, build_learner, training_call
from sac_bench.nets import Sizes
from sac_bench.plain import PlainSpec, plain_case

logger = logging.getLogger("bench_sac_profile")

OP_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("matmul", ("mm", "addmm", "bmm", "baddbmm", "matmul", "linear")),
    ("layer_norm", ("native_layer_norm", "native_layer_norm_backward", "layer_norm")),
    (
        "copies/alloc/views",
        (
            "copy_", "clone", "cat", "stack", "contiguous", "expand", "transpose", "view",
            "t", "permute", "unsqueeze", "squeeze", "select", "slice", "empty", "empty_like",
            "zeros", "zeros_like", "zero_", "fill_", "to", "_to_copy", "detach", "as_strided",
            "resize_", "reshape", "_unsafe_view", "index", "index_select", "chunk", "split",
        ),
    ),
)  # fmt: skip


def op_group(name: str) -> str:
    """``matmul``, ``layer_norm``, ``copies/alloc/views``, ``elementwise/reductions`` (other aten
    ops) or ``python`` (labels: ``record_function`` ranges, optimizer and autograd wrappers,
    whose self time is the Python between their ops)."""
    if not name.startswith("aten::"):
        return "python"
    base = name.removeprefix("aten::")
    for group, names in OP_GROUPS:
        if base in names:
            return group
    return "elementwise/reductions"


def run_profile(sizes: Sizes, args: argparse.Namespace) -> dict[str, Any]:
    """Top ops by self CPU time of one config (``--profile plain``: batched, E = max(E)).

    ``torch.profiler`` times ops by wall clock, so on a loaded machine the shares are the
    meaningful part; labels (``python`` group) are also listed with their inclusive time.
    """
    from torch.profiler import ProfilerActivity, profile

    if args.profile == "plain":
        E = max(args.ensemble)
        case = plain_case("plain", sizes, PlainSpec(ensemble=E, subset=min(2, E), batched=True))
        title = f"plain batched update, E = {E}, actor every step"
    else:
        rl = build_learner(args.learner, sizes, args, max(args.ensemble))
        source = ReplaySource(sizes, rl.plain.gamma, rl.columns_kwargs)
        case = training_call(rl, source, args.steps_per_call)
        title = f"{args.learner}: {case.name}"
    case.block(args.warmup)
    if case.prepare is not None:
        case.prepare(args.updates)
        case.prepare = None
    with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
        seconds = case.block(args.updates)
    steps = args.updates * case.steps_per_call
    events = prof.key_averages()
    total_self = sum(e.self_cpu_time_total for e in events)
    groups: dict[str, float] = defaultdict(float)
    for e in events:
        groups[op_group(e.key)] += e.self_cpu_time_total
    matmul_flops = sum(e.flops for e in events if op_group(e.key) == "matmul" and e.flops)
    top = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)[: args.top]
    labels = sorted(
        (e for e in events if op_group(e.key) == "python"),
        key=lambda e: e.cpu_time_total,
        reverse=True,
    )[: args.top]
    logger.info("")
    logger.info(
        "profile: %s, %d gradient steps, %.1f ms per step (%s clock, under the profiler)",
        title,
        steps,
        1000 * seconds / steps,
        args.clock,
    )
    logger.info("%-44s %9s %7s %8s", "op (self time)", "ms/step", "share", "calls")
    top_rows = []
    for e in top:
        row = {
            "op": e.key,
            "self_ms_per_step": e.self_cpu_time_total / 1000 / steps,
            "share": e.self_cpu_time_total / total_self,
            "calls_per_step": e.count / steps,
            "group": op_group(e.key),
        }
        top_rows.append(row)
        logger.info(
            "%-44s %9.2f %6.1f%% %8.1f",
            e.key[:44],
            row["self_ms_per_step"],
            100 * row["share"],
            row["calls_per_step"],
        )
    logger.info("by group (self time):")
    for group, us in sorted(groups.items(), key=lambda kv: -kv[1]):
        logger.info(
            "  %-26s %6.1f%%  %8.2f ms/step", group, 100 * us / total_self, us / 1e3 / steps
        )
    logger.info("labelled ranges (inclusive time):")
    label_rows = []
    for e in labels:
        label_rows.append({"label": e.key, "ms_per_step": e.cpu_time_total / 1e3 / steps})
        logger.info("  %-42s %8.2f ms/step", e.key[:42], e.cpu_time_total / 1e3 / steps)
    matmul_us = groups["matmul"]
    gflops = matmul_flops / (matmul_us * 1e-6) / 1e9 if matmul_us else float("nan")
    logger.info(
        "matmul throughput: %.1f GFLOP/s (%.2f GFLOP per step)", gflops, matmul_flops / 1e9 / steps
    )
    return {
        "title": title,
        "top": top_rows,
        "labels": label_rows,
        "groups_share": {g: us / total_self for g, us in groups.items()},
        "matmul_gflops_per_s": gflops,
        "matmul_gflop_per_step": matmul_flops / 1e9 / steps,
        "ms_per_step": 1000 * seconds / steps,
    }


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument(
        "--profile",
        choices=("plain", "rllib"),
        default="plain",
        help="the plain batched update or the training call of --learner",
    )
    parser.add_argument("--top", type=int, default=15, help="ops to list")
    cli.add_learner_args(parser)
    cli.add_common_args(parser)
    args = parser.parse_args(argv)
    cli.check_args(parser, args)
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    sizes, results = cli.start(args)
    try:
        results["profile"] = run_profile(sizes, args)
    except ValueError as err:
        logger.error("error: %s", err)
        return 2
    cli.write_json(args, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
