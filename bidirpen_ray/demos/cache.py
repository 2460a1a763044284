"""Which demo file an experiment uses, and making it on first use (DESIGN.md "demos/").

With ``env.demos`` set, that file is used as is (validated when loaded). Otherwise the demos live in
``env.demo_dir`` under ManiSkill's dataset layout,
``<demo_dir>/<task>/motionplanning/trajectory.state.<control_mode>.physx_cpu.h5`` (the
``pd_joint_pos`` original beside it), and :func:`ensure_demos` generates them by motion planning
when the file is missing: ``bidirpen train --env PickCube-v1`` works on a fresh machine.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

from bidirpen_ray.demos.maniskill_format import load_demos
from bidirpen_ray.demos.motion_planning import PLANNER_CONTROL_MODE, generate_demos

if TYPE_CHECKING:
    from bidirpen_ray.config.schema import ExperimentConfig

logger = logging.getLogger(__name__)


def demo_path_for(exp: ExperimentConfig) -> Path:
    """The ``.h5`` the experiment's references and reverse starts come from."""
    if exp.env.demos is not None:
        return Path(exp.env.demos)
    base = Path(exp.env.demo_dir) / exp.env.name / "motionplanning"
    if exp.env.control_mode == PLANNER_CONTROL_MODE:
        return base / "trajectory.h5"
    return base / f"trajectory.state.{exp.env.control_mode}.physx_cpu.h5"


def ensure_demos(exp: ExperimentConfig) -> Path:
    """The demo file of ``exp``, generated first when it is the (missing) cached default.

    Raises:
        DemoFileError: A configured ``env.demos`` file is missing or invalid.
        DemoGenerationError: Generation failed (e.g. the task has no motion-planning solution).
    """
    path = demo_path_for(exp)
    if exp.env.demos is None and not path.exists():
        target = path.parent / "trajectory.h5"
        logger.info(
            "generating %d %s demos by motion planning into %s",
            exp.env.num_demos,
            exp.env.name,
            target,
        )
        overwrite = target.exists()  # an original without the converted file: redo both
        report = generate_demos(
            exp.env.name,
            exp.env.num_demos,
            target,
            control_mode=exp.env.control_mode,
            overwrite=overwrite,
        )
        logger.info(
            "%d demos in %.1fs (%d failed plans)",
            len(report.saved_seeds),
            report.seconds + report.conversion_seconds,
            len(report.failed_seeds),
        )
    # Validate now, on the driver, so a bad file fails before any worker starts.
    load_demos(path, env_id=exp.env.name)
    return path
