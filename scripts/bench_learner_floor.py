"""Our learners' update cost against the GEMM floor of the same arithmetic, on one CPU core.

For each learner at its shipped ManiSkill PushCube-v1 sizes (``tune_configs/pushcube_rlpd.yaml``,
``pushcube_tdmpc2.yaml``, ``pushcube_dp.yaml``, read through ``bidirpen_ray.config.load_config``;
observation and action sizes from the env the config names), three cases alternate in one run:

* ``floor`` (a): the update's GEMM-class ops alone -- every matrix product and convolution of
  one update, forward and backward, replayed at the same shapes on random tensors. Matrix
  products and convolutions are nearly all of these updates' arithmetic, so the floor is what a
  perfect implementation of the same arithmetic would cost on this core: everything above it is
  elementwise work, optimizer steps, Python and framework overhead;
* ``plain`` (b): the same math in plain PyTorch with no RLlib: RLPD's ``sac_bench.plain.
  sac_update``; TD-MPC2's and Diffusion Policy's Ray-free losses + backward + optimizer steps
  (docs/method.md "RLPD", "TD-MPC2", "Diffusion Policy");
* ``ours`` (c): our RLlib learner, through the call its algorithm's ``training_step`` makes
  (``LearnerGroup.update``: n·B transition columns for RLPD, B sub-trajectories per update for
  TD-MPC2, a Ray Data iterator with ``num_iters`` for Diffusion Policy, which starts a local Ray).

Extra rows, each with its own floor: TD-MPC2's MPPI planning step for one env (``plan``) and
Diffusion Policy's DDIM sampling of one chunk (``ddim``); ``--no-inference`` skips them.

How the floor is computed (:mod:`floor_bench.gemm`): one call of the plain case runs under
``torch.profiler.profile(record_shapes=True)``; every outermost event among ``aten::mm``,
``aten::addmm``, ``aten::bmm``, ``aten::baddbmm`` (and ``mv``/``addmv``/``dot``/``addbmm``/
``_addmm_activation``), ``aten::convolution`` and ``aten::convolution_backward`` is kept with
its input shapes, strides, dtypes and scalar arguments (``aten::linear``/``aten::matmul``/
``aten::conv1d`` are not in the set, so their kernel-level children count once; a
convolution's ``_convolution``/``mkldnn_convolution`` children are not counted again). Those
calls are replayed through ``torch.ops.aten`` on random tensors of the recorded layout (one
tensor per distinct shape/strides/dtype, as an update reuses weights and activations between
forward and backward; ``--distinct-tensors``: one per input), under ``no_grad``; the floor is
the time of one update's replay, its GFLOP/s from ``torch.utils.flop_counter``. Our learner's
call is profiled once too, and a warning says when its GEMM FLOPs differ from the plain path's
by more than 1 % (then it does other arithmetic).

Timing: one torch thread (``--threads``), about ``--warmup`` warm-up updates per case, then
``--rounds`` rounds in which the cases alternate (order rotated each round), each block about
``--updates`` updates (whole calls: at least one call of our learner's), by process CPU time
(``--clock cpu``, default; ``--clock wall``); medians over rounds, ratios as medians of
within-round ratios. The table goes to the log (stderr); the last line, on stdout, is
``floor ratio rlpd=X.XX tdmpc2=X.XX dp=X.XX``: ours (c) ÷ floor (a) of each selected learner's
update, lower is better.

Usage:
    python scripts/bench_learner_floor.py [--learners rlpd tdmpc2 dp] [--updates 8]
        [--warmup 3] [--rounds 5] [--clock cpu] [--threads 1] [--json out.json]
    python scripts/bench_learner_floor.py --learners rlpd \\
        --set rlpd:algorithm.rlpd.critic_ensemble_size=10
    python scripts/bench_learner_floor.py --updates 2 --warmup 1 --rounds 1     # smoke run
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
from collections.abc import Sequence
from typing import Any

import torch
from floor_bench import common, dp, gemm, rlpd, tdmpc2
from floor_bench.timing import alternate_ms, ratio_ms
from sac_bench.timing import CLOCK, CLOCKS, Case, cpu_model

logger = logging.getLogger("bench_learner_floor")

LEARNERS = {"rlpd": rlpd.sections, "tdmpc2": tdmpc2.sections, "dp": dp.sections}
CASES = ("floor", "plain", "ours")


def profile_ops(case: Case) -> list[gemm.GemmOp]:
    """The GEMM-class ops of one call of ``case`` (its input prepared first)."""
    if case.prepare is not None:
        case.prepare(1)
    ops = gemm.capture(lambda: case.run(case.step))
    case.step += 1
    return ops


def run_section(learner: str, section: common.Section, args: argparse.Namespace) -> dict[str, Any]:
    """Floor, plain and ours of one row group, alternated; their rows and GEMM summaries."""
    section.plain.block(1)  # lazy state (optimizer moments) outside the capture
    plain_ops = profile_ops(section.plain)
    replay = gemm.Replay(plain_ops, share=not args.distinct_tensors)
    per = section.plain.steps_per_call
    plain_flops = replay.flops()
    probe = section.ours_probe or section.ours
    ours_ops = profile_ops(probe)
    ours_flops = gemm.Replay(ours_ops).flops()
    floor = Case("floor", lambda _: replay(), steps_per_call=per)
    ms = alternate_ms(
        [floor, section.plain, section.ours],
        warmup=args.warmup,
        updates=args.updates,
        rounds=args.rounds,
    )
    if section.close is not None:
        section.close()
    gflop = {
        "floor": plain_flops / per / 1e9,
        "plain": plain_flops / per / 1e9,
        "ours": ours_flops / probe.steps_per_call / 1e9,
    }
    if abs(gflop["ours"] - gflop["plain"]) > 0.01 * gflop["plain"]:
        logger.warning(
            "%s %s: ours runs %.4f GFLOP of GEMMs per update, the plain path %.4f (the floor is "
            "the plain path's)",
            learner,
            section.name,
            gflop["ours"],
            gflop["plain"],
        )
    labels = {
        "floor": f"GEMM replay, {len(plain_ops) / per:.0f} ops",
        "plain": section.info.get("plain", ""),
        "ours": section.info.get("ours", ""),
    }
    rows = []
    for name in CASES:
        median = statistics.median(ms[name])
        rows.append(
            {
                "case": name,
                "what": labels[name],
                "ms_per_update": median,
                "ms_rounds": ms[name],
                "ratio_to_floor": ratio_ms(ms, name, "floor"),
                "gemm_gflop_per_update": gflop[name],
                "gemm_gflop_per_s": gflop[name] / median * 1000.0,
            }
        )
    return {
        "section": section.name,
        "rows": rows,
        "sizes": section.info.get("sizes", {}),
        "gemm_plain": gemm.summary(plain_ops, plain_flops, per),
        "gemm_ours": gemm.summary(ours_ops, ours_flops, probe.steps_per_call),
    }


def overrides_for(learner: str, settings: Sequence[str]) -> list[str]:
    """``--set`` items for ``learner``: ``LEARNER:KEY=VALUE`` for it, ``KEY=VALUE`` for all."""
    chosen = []
    for item in settings:
        head, sep, rest = item.partition(":")
        if sep and head in LEARNERS:
            if head == learner:
                chosen.append(rest)
        else:
            chosen.append(item)
    return chosen


def log_table(results: dict[str, Any]) -> None:
    logger.info("")
    logger.info(
        "%s, torch %s, %d torch thread(s), clock %s, ms per update (plan: per env step, ddim: "
        "per chunk)",
        results["machine"],
        results["torch"],
        results["torch_threads"],
        results["clock"],
    )
    header = ("learner", "section", "case", "ms/update", "/ floor", "GEMM GFLOP", "GFLOP/s")
    logger.info("%-7s %-7s %-6s %10s %8s %11s %8s  %s", *header, "what")
    for learner, entry in results["learners"].items():
        for section in entry["sections"]:
            for row in section["rows"]:
                logger.info(
                    "%-7s %-7s %-6s %10.3f %8.2f %11.4f %8.1f  %s",
                    learner,
                    section["section"],
                    row["case"],
                    row["ms_per_update"],
                    row["ratio_to_floor"],
                    row["gemm_gflop_per_update"],
                    row["gemm_gflop_per_s"],
                    row["what"],
                )
            logger.info("%-7s %-7s sizes %s", learner, section["section"], section["sizes"])


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--learners", nargs="+", choices=list(LEARNERS), default=list(LEARNERS))
    parser.add_argument("--updates", type=int, default=8, help="updates per timed block")
    parser.add_argument("--warmup", type=int, default=3, help="warm-up updates per case")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--obs-dim", type=int, help="default: the env's observation size")
    parser.add_argument("--act-dim", type=int, help="default: the env's action size")
    parser.add_argument(
        "--dp-iters", type=int, help="DP: num_iters per update call (default: the config's)"
    )
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="[LEARNER:]KEY=VALUE",
        help="config overrides, for one learner with its prefix, else for all",
    )
    parser.add_argument("--no-inference", action="store_true", help="skip the plan/ddim rows")
    parser.add_argument(
        "--distinct-tensors",
        action="store_true",
        help="floor: a tensor of its own for every GEMM input (default: one per layout)",
    )
    parser.add_argument("--json", metavar="PATH", help="also write every number here")
    args = parser.parse_args(argv)
    for flag in ("updates", "rounds", "threads", "obs_dim", "act_dim", "dp_iters"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            parser.error(f"--{flag.replace('_', '-')} must be >= 1, got {value}")
    if args.warmup < 0:
        parser.error(f"--warmup must be >= 0, got {args.warmup}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("ray").setLevel(logging.ERROR)
    torch.set_num_threads(args.threads)
    CLOCK.use(args.clock)
    results: dict[str, Any] = {
        "machine": cpu_model(),
        "torch": torch.__version__,
        "torch_threads": args.threads,
        "clock": args.clock,
        "args": vars(args),
        "learners": {},
    }
    try:
        for learner in args.learners:
            exp = common.experiment(learner, overrides_for(learner, args.set))
            obs_space, act_space = common.spaces(exp, args.obs_dim, args.act_dim)
            sections = LEARNERS[learner](exp, obs_space, act_space, args)
            if args.no_inference:
                sections = [s for s in sections if s.name == "update"]
            torch.set_num_threads(args.threads)
            entry: dict[str, Any] = {"config": str(common.CONFIGS[learner]), "sections": []}
            for section in sections:
                logger.info("%s: %s ...", learner, section.name)
                entry["sections"].append(run_section(learner, section, args))
            results["learners"][learner] = entry
    except ValueError as err:
        logger.error("error: %s", err)
        return 2
    finally:
        import ray

        if ray.is_initialized():
            ray.shutdown()
    results["floor_ratio"] = {
        learner: next(r for r in entry["sections"][0]["rows"] if r["case"] == "ours")[
            "ratio_to_floor"
        ]
        for learner, entry in results["learners"].items()
    }
    log_table(results)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as out:
            json.dump(results, out, indent=2, default=str)
    sys.stderr.flush()
    ratios = " ".join(f"{k}={v:.2f}" for k, v in results["floor_ratio"].items())
    print(f"floor ratio {ratios}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
