"""Fingerprints of short seeded runs: proof that a restructuring changed no number.

Each case trains one algorithm for a few iterations from a fixed seed, through the same
:class:`~bidirpen_ray.training.TrainingRun` that ``bidirpen train`` uses, then records

- ``weights``: a SHA-256 over the final RL module's tensors (the sorted per-tensor digests, so
  a parameter that is only renamed or moved keeps the fingerprint),
- ``success`` / ``episodes``: the protocol's evaluation of the final policy (a few episodes),
- ``env_steps`` and the last training ``return``.

Two runs of the same code on one machine give the same fingerprints (the trials are
deterministic there); a code change that alters any arithmetic, the order of random draws or
the data a learner sees changes at least ``weights``. Run it before a restructuring and after,
on the same machine, and compare::

    python scripts/fingerprint.py --out /tmp/before.json          # on the old commit
    python scripts/fingerprint.py --out /tmp/after.json --compare /tmp/before.json

Each case runs in a fresh Python process (its own local Ray), so one case's state never leaks
into the next. ``--only CASE`` runs a subset. Fingerprints depend on the processor kind and the
library versions: compare only runs made on one machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

logger = logging.getLogger("fingerprint")

REPO = Path(__file__).resolve().parents[1]

#: Overrides every case shares: one process, a seeded short evaluation, no MLflow.
COMMON: tuple[str, ...] = (
    "seed=7",
    "tracking.enabled=false",
    "algorithm.num_env_runners=0",
    "evaluation.seed=10000",
    "evaluation.interval_env_steps=null",
    "evaluation.interval_iterations=null",
)

#: The ManiSkill cases' demos: five, one count everywhere a config names one.
PUSHCUBE_DEMOS: tuple[str, ...] = ("env.num_demos=5",)


@dataclass(frozen=True)
class Case:
    """One fingerprinted run: a config file, its overrides and the evaluation episodes."""

    config: str
    overrides: tuple[str, ...]
    episodes: int
    #: False for a run that does not repeat even on one machine; such a case is run and printed,
    #: but its comparison cannot prove anything. RLlib's stock SAC: its iterations end on
    #: wall-clock time, and with that bound removed two seeded runs still differed here (1628
    #: and 1619 env steps). Diffusion Policy: Ray Data's local shuffle of its training windows
    #: draws an unseeded generator (two runs of one commit: 880048f68d3cf58f, 633c4805990b9291;
    #: with that shuffle seeded for a check, old and new code gave the same weights).
    repeats: bool = True


def _variant(penalty: bool, bidirectional: bool) -> tuple[str, ...]:
    return (
        f"penalty.enabled={str(penalty).lower()}",
        f"curriculum.bidirectional={str(bidirectional).lower()}",
    )


GRID = "tune_configs/grid_maze.yaml"
GRID_SAC = "tune_configs/grid_maze_5x5_sac.yaml"

#: Every algorithm, on the grid where it applies and on PushCube-v1 for the continuous ones;
#: penalty + bidirectional wherever the algorithm takes them (the most code on the path).
CASES: dict[str, Case] = {
    "ppo-grid": Case(GRID, ("algorithm.name=ppo", "stop.iterations=2", *_variant(True, True)), 20),
    "ppo_kl-grid": Case(
        GRID,
        ("algorithm.name=ppo_kl", "stop.iterations=2", "penalty.beta=0.1", *_variant(True, True)),
        20,
    ),
    "ppo_lagrangian-grid": Case(
        GRID, ("algorithm.name=ppo_lagrangian", "stop.iterations=2", *_variant(True, True)), 20
    ),
    "sac-grid": Case(
        GRID_SAC,
        (
            "algorithm.name=sac",
            "stop.env_steps=1600",
            "algorithm.sac.learning_starts=500",
            *_variant(True, True),
        ),
        20,
    ),
    "rlpd-grid": Case(
        GRID_SAC,
        (
            "algorithm.name=rlpd",
            "stop.env_steps=1600",
            "algorithm.sac.learning_starts=500",
            *_variant(True, True),
        ),
        20,
    ),
    "rllib_sac-grid": Case(
        GRID_SAC,
        (
            "algorithm.name=rllib_sac",
            "stop.env_steps=1600",
            "algorithm.sac.learning_starts=500",
            *_variant(False, False),
        ),
        20,
        repeats=False,
    ),
    "ppo-pushcube": Case(
        "tune_configs/pickcube.yaml",
        (
            "env.name=PushCube-v1",
            "algorithm.name=ppo",
            "algorithm.train_batch_size=400",
            "algorithm.minibatch_size=200",
            "algorithm.num_epochs=2",
            "stop.iterations=2",
            *PUSHCUBE_DEMOS,
            *_variant(True, True),
        ),
        5,
    ),
    "sac-pushcube": Case(
        "tune_configs/pushcube_rlpd.yaml",
        (
            "algorithm.name=sac",
            "stop.env_steps=1200",
            "algorithm.sac.learning_starts=600",
            *PUSHCUBE_DEMOS,
            *_variant(True, True),
        ),
        5,
    ),
    "rlpd-pushcube": Case(
        "tune_configs/pushcube_rlpd.yaml",
        (
            "stop.env_steps=1200",
            "algorithm.sac.learning_starts=600",
            *PUSHCUBE_DEMOS,
            *_variant(True, True),
        ),
        5,
    ),
    "dp-pushcube": Case(
        "tune_configs/pushcube_dp.yaml",
        (
            "stop.iterations=2",
            "algorithm.dp.gradient_steps_per_iteration=20",
            "algorithm.dp.rollout_steps_per_iteration=100",
            *PUSHCUBE_DEMOS,
            *_variant(True, True),
        ),
        3,
        repeats=False,
    ),
    "tdmpc2-pushcube": Case(
        "tune_configs/pushcube_tdmpc2.yaml",
        (
            "stop.env_steps=700",
            "algorithm.tdmpc2.seed_steps=400",
            "algorithm.tdmpc2.rollout_steps_per_iteration=100",
            *PUSHCUBE_DEMOS,
            *_variant(True, True),
        ),
        2,
    ),
}

#: Overrides a case needs on code that names a setting differently: ``{case: extra overrides}``,
#: read from the environment variable ``BIDIRPEN_FINGERPRINT_EXTRA`` (JSON) so an old commit's
#: field names can be given without editing this file.
EXTRA_ENV = "BIDIRPEN_FINGERPRINT_EXTRA"
#: The demo cache of one invocation: a fresh folder, so the demos are made by the code under test.
DEMOS_ENV = "BIDIRPEN_FINGERPRINT_DEMOS"


def weights_digest(state: dict[str, Any]) -> tuple[str, int]:
    """SHA-256 over the sorted digests of every tensor in a (nested) state dict, and the count."""
    import numpy as np
    import torch

    digests: list[str] = []

    def visit(value: Any) -> None:
        if isinstance(value, dict):
            for item in value.values():
                visit(item)
        elif isinstance(value, torch.Tensor):
            array = value.detach().cpu().contiguous().numpy()
            digests.append(hashlib.sha256(array.tobytes() + str(array.dtype).encode()).hexdigest())
        elif isinstance(value, np.ndarray):
            digests.append(hashlib.sha256(value.tobytes() + str(value.dtype).encode()).hexdigest())

    visit(state)
    digests.sort()
    return hashlib.sha256("".join(digests).encode()).hexdigest()[:16], len(digests)


def run_case(name: str) -> dict[str, Any]:
    """Train and evaluate one case in this process; its fingerprint as a dict."""
    from bidirpen_ray.config.loader import load_config
    from bidirpen_ray.training import TrainingRun, ensure_ray

    case = CASES[name]
    extra = json.loads(os.environ.get(EXTRA_ENV, "{}")).get(name, [])
    overrides = [
        *COMMON,
        f"env.demo_dir={os.environ[DEMOS_ENV]}",
        f"evaluation.episodes={case.episodes}",
        *case.overrides,
        *extra,
    ]
    exp = load_config(REPO / case.config, overrides)
    run = TrainingRun(exp)
    run.prepare()
    ensure_ray(num_cpus=2)
    started = time.perf_counter()
    with run:
        last = None
        for report in run.iterations():
            last = report
        evaluation = run.evaluate()
        module = run.algorithm.get_module()
        weights, tensors = weights_digest(module.state_dict())
    assert last is not None
    return {
        "case": name,
        "weights": weights,
        "tensors": tensors,
        "success": evaluation.success_rate,
        "episodes": evaluation.episodes,
        "env_steps": last.env_steps,
        "return": round(float(last.episode_return_mean), 6),
        "seconds": round(time.perf_counter() - started, 1),
    }


def _compare(found: list[dict[str, Any]], reference_path: Path) -> int:
    reference = {row["case"]: row for row in json.loads(reference_path.read_text())["cases"]}
    keys = ("weights", "tensors", "success", "episodes", "env_steps", "return")
    moved = 0
    for row in found:
        before = reference.get(row["case"])
        if before is None:
            logger.info("%-22s new case (no reference)", row["case"])
            continue
        diff = [k for k in keys if before.get(k) != row.get(k)]
        if not CASES[row["case"]].repeats:
            logger.info(
                "%-22s not comparable (the run does not repeat on one machine)", row["case"]
            )
        elif diff:
            moved += 1
            logger.info(
                "%-22s MOVED %s",
                row["case"],
                ", ".join(f"{k}: {before.get(k)} -> {row.get(k)}" for k in diff),
            )
        else:
            logger.info("%-22s identical", row["case"])
    return moved


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="write the fingerprints here (JSON)")
    parser.add_argument("--only", nargs="+", choices=sorted(CASES), help="run these cases only")
    parser.add_argument("--compare", type=Path, help="a reference JSON: report each case's change")
    parser.add_argument("--case", choices=sorted(CASES), help=argparse.SUPPRESS)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    if args.case:
        sys.stdout.write("FINGERPRINT " + json.dumps(run_case(args.case)) + "\n")
        return 0

    rows: list[dict[str, Any]] = []
    failed: list[str] = []
    demos = tempfile.mkdtemp(prefix="bidirpen-fingerprint-demos-")
    for name in args.only or list(CASES):
        process = subprocess.run(
            [sys.executable, __file__, "--case", name],
            capture_output=True,
            text=True,
            check=False,
            cwd=tempfile.gettempdir(),
            env={**os.environ, "PYTHONHASHSEED": "0", DEMOS_ENV: demos},
        )
        line = next((x for x in process.stdout.splitlines() if x.startswith("FINGERPRINT ")), None)
        if process.returncode != 0 or line is None:
            failed.append(name)
            logger.error("%s failed (rc %d):\n%s", name, process.returncode, process.stderr[-3000:])
            continue
        row = json.loads(line.removeprefix("FINGERPRINT "))
        rows.append(row)
        logger.info(
            "%-22s weights %s (%d tensors)  success %.2f/%d  env steps %d  return %.4f  %.0fs",
            name,
            row["weights"],
            row["tensors"],
            row["success"],
            row["episodes"],
            row["env_steps"],
            row["return"],
            row["seconds"],
        )
    if args.out:
        commit = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=False,
        ).stdout.strip()
        args.out.write_text(json.dumps({"commit": commit, "cases": rows}, indent=1) + "\n")
    moved = _compare(rows, args.compare) if args.compare else 0
    if failed:
        logger.error("failed cases: %s", ", ".join(failed))
    return 1 if failed or moved else 0


if __name__ == "__main__":
    sys.exit(main())
