"""BidirRLPD's bad input from the CLI: each a clear error naming what is wrong, exit 2, no
traceback, before Ray starts or anything is trained (docs/usage/configs.md, "Config errors")."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


def _train(tmp_path: Path, *overrides: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            sys.executable, "-m", "bidirpen_ray.cli", "train", "--no-tracking",
            "--algo", "rlpd", *(arg for o in overrides for arg in ("--set", o)),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env=None,
    )  # fmt: skip


def _assert_user_error(proc: subprocess.CompletedProcess[str], *fragments: str) -> None:
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    for fragment in fragments:
        assert fragment in out, (fragment, out[-3000:])


@pytest.mark.parametrize(
    ("override", "fragments"),
    [
        ("algorithm.rlpd.demo_fraction=1.5", ("algorithm.rlpd.demo_fraction", "1")),
        ("algorithm.rlpd.utd_ratio=0", ("algorithm.rlpd.utd_ratio", "greater than 0")),
        (
            "algorithm.rlpd.distill_weight=-1",
            ("algorithm.rlpd.distill_weight", "greater than or equal to 0"),
        ),
    ],
)
def test_out_of_range_rlpd_settings(
    tmp_path: Path, override: str, fragments: tuple[str, ...]
) -> None:
    _assert_user_error(_train(tmp_path, "env.name=PickCube-v1", override), *fragments)


def test_distillation_without_demo_rows(tmp_path: Path) -> None:
    proc = _train(
        tmp_path,
        "env.name=PickCube-v1",
        "algorithm.rlpd.distill_weight=1.0",
        "algorithm.rlpd.demo_fraction=0",
    )
    _assert_user_error(proc, "algorithm.rlpd", "distill_weight", "demo_fraction > 0")


def test_a_missing_demo_file(tmp_path: Path) -> None:
    missing = tmp_path / "none.h5"
    proc = _train(tmp_path, "env.name=PickCube-v1", f"env.demos={missing}")
    _assert_user_error(proc, str(missing), "file not found")


def test_demos_of_another_task(tmp_path: Path, pickcube_demos: Path) -> None:
    proc = _train(tmp_path, "env.name=PushCube-v1", f"env.demos={pickcube_demos}")
    _assert_user_error(proc, "'PickCube-v1'", "'PushCube-v1'")


def test_demos_of_another_controller(tmp_path: Path, pickcube_demo_dir: Path) -> None:
    # The planner's own file: pd_joint_pos actions, the training controller is joint deltas.
    raw = next(pickcube_demo_dir.rglob("trajectory.h5"))
    proc = _train(tmp_path, "env.name=PickCube-v1", f"env.demos={raw}")
    _assert_user_error(proc, "pd_joint_pos", "pd_joint_delta_pos", "--control-mode")
