"""Gradient updates per second of the plain-PyTorch SAC/RLPD update on CPU, and cheap speedups.

The plain update (:func:`sac_bench.plain.sac_update`, CleanRL style, RFCL's recipe: a LayerNorm
critic ensemble with the random-subset min target, docs/method.md "RLPD") is the yardstick of our
learner (``scripts/bench_sac_learner.py``). This script times it alone, on one torch thread,
by process CPU time (``--clock cpu``, default; ``--clock wall``), the median over ``--rounds``
rounds in which the cases alternate (order rotated each round); every ratio is the median of
within-round ratios. Sections (``--section``, default both):

* ``plain``: the ensemble as a Python loop of E critics vs one batched network with stacked
  ``[E, in, out]`` weights, actor every 1 and 2 steps, per E of ``--ensemble``.
* ``speedups``: cheap changes to the plain update at E = max(``--ensemble``), each as a ratio to
  it: Adam ``foreach=True``, Adam ``fused=True``, Polyak by ``torch._foreach_lerp_``, fused +
  lerp; and ``torch.compile`` of the whole update, in a subprocess with a time limit
  (``--compile-timeout`` s, 0 skips it).

Sizes: ``--obs-dim`` 42, ``--act-dim`` 8 (PickCube-v1, ``pd_joint_delta_pos``), ``--batch`` 256,
``--hidden`` 256 256 256. The plain update is checked first (batched ensemble = loop, log π =
RLlib's).

Usage:
    python scripts/bench_sac_update.py [--section plain speedups] [--ensemble 2 10]
        [--updates 8] [--warmup 3] [--rounds 5] [--compile-timeout 480] [--json out.json]
    python scripts/bench_sac_update.py --section plain --ensemble 2 --obs-dim 35 --hidden 256 256
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

import torch
from sac_bench import cli
from sac_bench.nets import Sizes
from sac_bench.plain import PlainSAC, PlainSpec, plain_case, random_batch, sac_update
from sac_bench.timing import Case, alternate, ratio

logger = logging.getLogger("bench_sac_update")

SECTIONS = ("plain", "speedups")


def section_plain(sizes: Sizes, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Loop vs batched ensemble, actor every 1 and 2 steps: per E of ``--ensemble``, the four
    cases alternate in one run, so every ratio within an E is a same-round ratio."""
    rows = []
    for E in args.ensemble:
        cases = [
            plain_case(
                f"{kind}/{freq}",
                sizes,
                PlainSpec(
                    ensemble=E,
                    subset=min(2, E),
                    batched=kind == "batched",
                    actor_update_freq=freq,
                ),
            )
            for freq in (1, 2)
            for kind in ("loop", "batched")
        ]
        rates = alternate(cases, warmup=args.warmup, updates=args.updates, rounds=args.rounds)
        for freq in (1, 2):
            for kind in ("loop", "batched"):
                name = f"{kind}/{freq}"
                rows.append(
                    {
                        "critics": kind,
                        "E": E,
                        "actor_update_freq": freq,
                        "updates_per_s": statistics.median(rates[name]),
                        "rounds": rates[name],
                        "batched_over_loop": ratio(rates, f"batched/{freq}", f"loop/{freq}"),
                        "over_actor_every_step": ratio(rates, name, f"{kind}/1"),
                    }
                )
    logger.info("")
    logger.info(
        "plain SAC/RLPD update: obs %d, act %d, batch %d, hidden %s, LayerNorm critics, 1 thread",
        sizes.obs,
        sizes.act,
        sizes.batch,
        list(sizes.hidden),
    )
    logger.info(
        "%-8s %3s %12s %10s %10s %13s %12s",
        "critics",
        "E",
        "actor every",
        "updates/s",
        "ms/update",
        "batched/loop",
        "/ every 1",
    )
    for row in rows:
        logger.info(
            "%-8s %3d %12d %10.2f %10.1f %13s %12.3f",
            row["critics"],
            row["E"],
            row["actor_update_freq"],
            row["updates_per_s"],
            1000 / row["updates_per_s"],
            f"{row['batched_over_loop']:.3f}" if row["critics"] == "batched" else "",
            row["over_actor_every_step"],
        )
    return rows


SPEEDUPS: dict[str, dict[str, Any]] = {
    "adam foreach": {"adam": "foreach"},
    "adam fused": {"adam": "fused"},
    "polyak lerp": {"polyak": "lerp"},
    "fused + lerp": {"adam": "fused", "polyak": "lerp"},
}


def section_speedups(sizes: Sizes, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Each cheap change as a ratio to the plain default, loop and batched, E = max(--ensemble)."""
    E = max(args.ensemble)
    rows = []
    for batched in (False, True):
        base = PlainSpec(ensemble=E, subset=min(2, E), batched=batched)
        cases = [plain_case("default", sizes, base)]
        cases += [
            plain_case(name, sizes, dataclasses.replace(base, **change))
            for name, change in SPEEDUPS.items()
        ]
        rates = alternate(cases, warmup=args.warmup, updates=args.updates, rounds=args.rounds)
        for case in cases:
            rows.append(
                {
                    "critics": "batched" if batched else "loop",
                    "E": E,
                    "change": case.name,
                    "updates_per_s": statistics.median(rates[case.name]),
                    "ratio_to_default": ratio(rates, case.name, "default"),
                }
            )
    if args.compile_timeout > 0:
        rows.append(compile_probe(sizes, E, args))
    logger.info("")
    logger.info(
        "cheap speedups of the plain update, E = %d, actor every step (ratio to default, same run)",
        E,
    )
    logger.info("%-8s %-16s %10s %8s", "critics", "change", "updates/s", "ratio")
    for row in rows:
        if "error" in row:
            logger.info("%-8s %-16s %s", row["critics"], row["change"], row["error"])
            continue
        logger.info(
            "%-8s %-16s %10.2f %8.3f",
            row["critics"],
            row["change"],
            row["updates_per_s"],
            row["ratio_to_default"],
        )
    return rows


def compile_probe(sizes: Sizes, E: int, args: argparse.Namespace) -> dict[str, Any]:
    """``torch.compile`` of the whole batched update vs eager, in a subprocess with a time limit."""
    command = [
        sys.executable,
        __file__,
        "--compile-probe",
        "--ensemble",
        str(E),
        "--updates",
        str(args.updates),
        "--warmup",
        str(args.warmup),
        "--rounds",
        str(args.rounds),
        "--clock",
        args.clock,
        "--obs-dim",
        str(sizes.obs),
        "--act-dim",
        str(sizes.act),
        "--batch",
        str(sizes.batch),
        "--hidden",
        *map(str, sizes.hidden),
    ]
    row: dict[str, Any] = {"critics": "batched", "E": E, "change": "torch.compile"}
    tick = time.perf_counter()
    try:
        done = subprocess.run(
            command, capture_output=True, text=True, timeout=args.compile_timeout, check=False
        )
    except subprocess.TimeoutExpired:
        row["error"] = f"no result within {args.compile_timeout} s (compile + timing)"
        return row
    row["wall_s"] = time.perf_counter() - tick
    last = done.stdout.strip().splitlines()[-1:] if done.stdout.strip() else []
    if done.returncode != 0 or not last:
        tail = done.stderr.strip().splitlines()[-1:] or ["no output"]
        row["error"] = f"failed (exit {done.returncode}): {tail[0][:160]}"
        return row
    row.update(json.loads(last[0]))
    return row


def run_compile_probe(sizes: Sizes, args: argparse.Namespace) -> None:
    """Child of :func:`compile_probe`: prints one JSON line {updates_per_s, ratio_to_default}."""
    E = max(args.ensemble)
    spec = PlainSpec(ensemble=E, subset=min(2, E), batched=True)
    eager = plain_case("default", sizes, spec)
    torch.manual_seed(0)
    sac = PlainSAC.build(sizes, spec)
    batch = random_batch(sizes)
    compiled_update = torch.compile(sac_update)
    tick = time.perf_counter()
    for step in range(2):  # both actor branches are traced here
        compiled_update(sac, batch, step)
    compile_s = time.perf_counter() - tick
    compiled = Case("compiled", lambda step: compiled_update(sac, batch, step))
    rates = alternate(
        [eager, compiled], warmup=args.warmup, updates=args.updates, rounds=args.rounds
    )
    print(
        json.dumps(
            {
                "updates_per_s": statistics.median(rates["compiled"]),
                "ratio_to_default": ratio(rates, "compiled", "default"),
                "compile_s": compile_s,
            }
        )
    )


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--section", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    cli.add_common_args(parser)
    parser.add_argument(
        "--compile-timeout", type=float, default=300.0, help="seconds; 0 skips torch.compile"
    )
    parser.add_argument("--compile-probe", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    cli.check_args(parser, args)
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.compile_probe:
        run_compile_probe(cli.setup(args), args)
        return 0
    sizes, results = cli.start(args)
    try:
        if "plain" in args.section:
            results["plain"] = section_plain(sizes, args)
        if "speedups" in args.section:
            results["speedups"] = section_speedups(sizes, args)
    except ValueError as err:
        logger.error("error: %s", err)
        return 2
    cli.write_json(args, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
