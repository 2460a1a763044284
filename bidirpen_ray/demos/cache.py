"""Which demo file an experiment uses, and making it on first use, on the driver (docs/method.md
"Reference trajectories").

With ``env.demos`` set, that file is used as is (validated when loaded). Otherwise the demos live
in ``env.demo_dir`` under ManiSkill's dataset layout, one folder per task and source:

* ManiSkill tasks: ``<demo_dir>/<task>/motionplanning/trajectory.state.<control_mode>.physx_cpu.h5``
  (the ``pd_joint_pos`` original beside it), made by motion planning;
* grid mazes: ``<demo_dir>/<task>/bfs/trajectory.<observation>.<starts>.h5`` (``starts`` is
  ``random<d>`` for random starts at BFS distance ≥ d, else ``fixed``), made by BFS.

:func:`ensure_demos` generates the file when it is missing, so ``bidirpen train --env
PickCube-v1`` works on a fresh machine, and every consumer (curriculum, references, RLPD,
``ppo_kl``) then reads the same :class:`~bidirpen_ray.demos.maniskill_format.DemoDataset`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from bidirpen_ray.demos.grid_demos import write_grid_demos
from bidirpen_ray.demos.maniskill_format import DemoFileError, demo_file_pair, load_demos
from bidirpen_ray.demos.motion_planning import PLANNER_CONTROL_MODE, generate_demos
from bidirpen_ray.envs.registry import get_entry, is_known_env
from bidirpen_ray.specs import DemoSpec

logger = logging.getLogger(__name__)

#: Env kwargs of a grid task that change its demos (and so name its cached file).
GRID_DEMO_KWARGS: tuple[str, ...] = ("random_start", "min_start_distance", "observation")


def default_demo_path(demo_dir: str | Path, env_id: str, env_kwargs: Mapping[str, Any]) -> Path:
    """The cached demo ``.h5`` of ``env_id`` under ``demo_dir`` (module docstring's layout).

    ``env_kwargs``: ManiSkill tasks need ``control_mode``; grid tasks the
    :data:`GRID_DEMO_KWARGS`.
    """
    if _family(env_id) == "grid_maze":
        starts = (
            f"random{int(env_kwargs['min_start_distance'])}"
            if env_kwargs["random_start"]
            else "fixed"
        )
        name = f"trajectory.{env_kwargs['observation']}.{starts}.h5"
        return Path(demo_dir) / env_id / "bfs" / name
    base = Path(demo_dir) / env_id / "motionplanning"
    control_mode = env_kwargs["control_mode"]
    if control_mode == PLANNER_CONTROL_MODE:
        return base / "trajectory.h5"
    return base / f"trajectory.state.{control_mode}.physx_cpu.h5"


def ensure_demos(spec: DemoSpec) -> Path:
    """The demo file of ``spec``, generated first when it is the (missing) cached default.

    Runs on the driver before any algorithm is built: no EnvRunner or learner makes demos.

    Raises:
        DemoFileError: A configured ``env.demos`` file is missing or invalid, or a cached grid
            file was made with other env kwargs.
        DemoGenerationError: Generation failed (e.g. the task has no motion-planning solution).
    """
    path = Path(spec.path)
    if spec.generate and not path.exists():
        if _family(spec.env_id) == "grid_maze":
            _write_atomically(spec, path)
        else:
            _plan_maniskill_demos(spec, path)
    # Validate now, on the driver, so a bad file fails before any worker starts.
    dataset = load_demos(path, env_id=spec.env_id)
    if spec.generate and _family(spec.env_id) == "grid_maze":
        recorded = {k: dataset.env_kwargs.get(k) for k in GRID_DEMO_KWARGS}
        wanted = {k: spec.env_kwargs.get(k) for k in GRID_DEMO_KWARGS}
        if recorded != wanted:
            raise DemoFileError(
                f"{dataset.json_path}: made with env kwargs {recorded}, but {wanted} are "
                "configured; delete the pair to regenerate it"
            )
    return path


def _family(env_id: str) -> str:
    is_known_env(env_id)  # a ManiSkill id outside the table gets its row
    return get_entry(env_id).family


def _write_atomically(spec: DemoSpec, path: Path) -> None:
    """Write the grid pair under a temporary name, then move it in place (json first)."""
    logger.info("generating %d %s demos by BFS into %s", spec.generate_count, spec.env_id, path)
    tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}.h5")
    write_grid_demos(spec.env_id, spec.env_kwargs, spec.generate_count, tmp)
    tmp_h5, tmp_json = demo_file_pair(tmp)
    h5_path, json_path = demo_file_pair(path)
    os.replace(tmp_json, json_path)
    os.replace(tmp_h5, h5_path)


def _plan_maniskill_demos(spec: DemoSpec, path: Path) -> None:
    target = path.parent / "trajectory.h5"
    logger.info(
        "generating %d %s demos by motion planning into %s",
        spec.generate_count,
        spec.env_id,
        target,
    )
    overwrite = target.exists()  # an original without the converted file: redo both
    report = generate_demos(
        spec.env_id,
        spec.generate_count,
        target,
        control_mode=str(spec.env_kwargs["control_mode"]),
        overwrite=overwrite,
    )
    logger.info(
        "%d demos in %.1fs (%d failed plans)",
        len(report.saved_seeds),
        report.seconds + report.conversion_seconds,
        len(report.failed_seeds),
    )
