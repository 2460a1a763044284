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

import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from bidirpen_ray.demos.grid_demos import write_grid_demos
from bidirpen_ray.demos.maniskill_format import (
    DemoDataset,
    DemoFileError,
    demo_file_pair,
    load_demos,
)
from bidirpen_ray.demos.motion_planning import (
    PLANNER_CONTROL_MODE,
    DemoGenerationError,
    generate_demos,
)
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


def ensure_demos(spec: DemoSpec, *, control_mode: str | None = None) -> Path:
    """The demo file of ``spec``, generated first when it is the cached default and holds fewer
    than ``spec.num_demos`` demos (missing: none).

    Runs on the driver before any algorithm is built: no EnvRunner or learner makes demos. A
    cache holding fewer demos than the run asks for is extended: made again with the larger
    count from the same first seed, so the demos it held stay its first ones (BFS and motion
    planning are deterministic per reset seed). ManiSkill's conversion to the training
    controller drops a demo whose replay fails, so planning goes on with more seeds until the
    converted file holds ``num_demos``. ``control_mode``: the run's demos must all use this
    controller (a learner that replays their actions); None: any.

    Raises:
        DemoFileError: A configured ``env.demos`` file is missing, invalid or holds fewer than
            ``num_demos`` demos, or a cached grid file was made with other env kwargs.
        DemoGenerationError: Generation failed (e.g. the task has no motion-planning solution).
    """
    path = Path(spec.path)
    grid = _family(spec.env_id) == "grid_maze"
    if spec.generate:
        if spec.num_demos is None:
            raise ValueError(f"{path}: a generated demo cache needs a count (DemoSpec.num_demos)")
        held = _held_demos(path)
        if held < spec.num_demos:
            if held:
                logger.info(
                    "%s holds %d demos, %d asked for (env.num_demos): extending it",
                    path,
                    held,
                    spec.num_demos,
                )
            if grid:
                _write_atomically(spec, path)
            else:
                _plan_maniskill_demos(spec, path)
    # Validate now, on the driver, so a bad file fails before any worker starts.
    dataset = load_run_demos(spec, control_mode=control_mode)
    if spec.generate and grid:
        recorded = {k: dataset.env_kwargs.get(k) for k in GRID_DEMO_KWARGS}
        wanted = {k: spec.env_kwargs.get(k) for k in GRID_DEMO_KWARGS}
        if recorded != wanted:
            raise DemoFileError(
                f"{dataset.json_path}: made with env kwargs {recorded}, but {wanted} are "
                "configured; delete the pair to regenerate it"
            )
    return path


def load_run_demos(
    spec: DemoSpec, *, require_env_states: bool = True, control_mode: str | None = None
) -> DemoDataset:
    """The run's demos: the first ``spec.num_demos`` of its file, or all of it for ``None``
    (every consumer reads these).

    Raises:
        DemoFileError: The file is missing or invalid, or holds fewer than ``num_demos``.
    """
    return load_demos(
        spec.path,
        env_id=spec.env_id,
        require_env_states=require_env_states,
        control_mode=control_mode,
        count=spec.num_demos,
    )


def _held_demos(path: Path) -> int:
    """How many demos the pair at ``path`` lists (0 when either file is missing).

    Reads the ``.json`` only: counting must not load every trajectory of a large file.
    """
    h5_path, json_path = demo_file_pair(path)
    if not (h5_path.is_file() and json_path.is_file()):
        return 0
    try:
        episodes = json.loads(json_path.read_text()).get("episodes", [])
    except (OSError, ValueError) as err:
        raise DemoFileError(f"{json_path}: not readable as JSON ({err})") from err
    return len(episodes) if isinstance(episodes, list) else 0


def _family(env_id: str) -> str:
    is_known_env(env_id)  # a ManiSkill id outside the table gets its row
    return get_entry(env_id).family


def _write_atomically(spec: DemoSpec, path: Path) -> None:
    """Write the grid pair under a temporary name, then move it in place (json first)."""
    assert spec.num_demos is not None  # ensure_demos refuses a cache without a count
    logger.info("generating %d %s demos by BFS into %s", spec.num_demos, spec.env_id, path)
    tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}.h5")
    write_grid_demos(spec.env_id, spec.env_kwargs, spec.num_demos, tmp)
    tmp_h5, tmp_json = demo_file_pair(tmp)
    h5_path, json_path = demo_file_pair(path)
    os.replace(tmp_json, json_path)
    os.replace(tmp_h5, h5_path)


#: Rounds of planning more seeds when the conversion dropped demos (each round plans the
#: shortfall again; the conversion drops ~1 demo in 100 on PushCube, measured).
MAX_EXTENSION_ROUNDS = 5


def _plan_maniskill_demos(spec: DemoSpec, path: Path) -> None:
    """Plan ``spec.num_demos`` demos, converted to the training controller, into the cache."""
    assert spec.num_demos is not None  # ensure_demos refuses a cache without a count
    target = path.parent / "trajectory.h5"
    control_mode = str(spec.env_kwargs["control_mode"])
    planned = spec.num_demos
    for _ in range(MAX_EXTENSION_ROUNDS):
        logger.info(
            "generating %d %s demos by motion planning into %s", planned, spec.env_id, target
        )
        report = generate_demos(
            spec.env_id,
            planned,
            target,
            control_mode=control_mode,
            overwrite=target.exists(),  # an original without the converted file, or too few
        )
        kept = len(report.saved_seeds) if report.converted_count is None else report.converted_count
        logger.info(
            "%d demos in %.1fs (%d failed plans, %d kept in %s)",
            len(report.saved_seeds),
            report.seconds + report.conversion_seconds,
            len(report.failed_seeds),
            kept,
            control_mode,
        )
        if kept >= spec.num_demos:
            return
        planned += spec.num_demos - kept
    raise DemoGenerationError(
        f"{spec.env_id}: after {MAX_EXTENSION_ROUNDS} rounds of planning the conversion to "
        f"{control_mode} kept {kept} of the {spec.num_demos} demos asked for (env.num_demos)"
    )
