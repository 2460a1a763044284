"""Offline demonstrations from ManiSkill's own motion-planning solutions (§III.B, §III.C).

The reference ("optimal") trajectories τ* of the penalty (§III.B) and the start states of the
reverse curriculum (§III.C) come from ManiSkill's scripted motion-planning solutions
(``mani_skill.examples.motionplanning.panda``), run on the CPU simulator: no GPU and no download
needed. One demo per reset seed; a seed whose plan fails (an exception in the planner, or a plan
that does not end in success) is reported and skipped, and the next seed is tried.

Recording is ManiSkill's ``RecordEpisode`` wrapper, so the output is ManiSkill's trajectory
format (``.h5`` + ``.json``) with env states, actions, state observations, success flags and the
generating seed. The solutions drive the ``pd_joint_pos`` controller; ``control_mode`` converts
the file afterwards with ManiSkill's ``replay_trajectory`` tool, which writes
``<name>.state.<control_mode>.physx_cpu.h5`` beside it (ManiSkill's dataset naming).

Files are written into a temporary directory beside the target and moved into place only when
complete, so an interrupted run leaves no half-written demo file behind; an existing target is
never overwritten unless asked.
"""

from __future__ import annotations

import contextlib
import io
import logging
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bidirpen_ray.demos.maniskill_format import demo_file_pair
from bidirpen_ray.envs.maniskill_extra import require_maniskill
from bidirpen_ray.envs.vulkan import explain_vulkan_errors

logger = logging.getLogger(__name__)

#: Controller the motion-planning solutions drive.
PLANNER_CONTROL_MODE = "pd_joint_pos"


class DemoGenerationError(RuntimeError):
    """Demo generation could not produce what was asked (unsupported task, too many failures)."""


def motion_planning_solutions() -> Mapping[str, Callable[..., Any]]:
    """ManiSkill's table of tasks with a motion-planning solution (``MP_SOLUTIONS``).

    Raises:
        ManiSkillNotInstalledError: The ``[maniskill]`` extra is not installed.
    """
    require_maniskill("ManiSkill's motion-planning solutions")
    with contextlib.redirect_stdout(io.StringIO()):
        import mani_skill.envs  # noqa: F401  (registers the tasks)
        from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS
    return dict(MP_SOLUTIONS)


def supported_tasks() -> list[str]:
    """Sorted task ids that ``generate_demos`` can make demos for."""
    return sorted(motion_planning_solutions())


@dataclass(frozen=True)
class GenerationReport:
    """What one ``generate_demos`` call produced.

    Attributes:
        env_id: The task.
        h5_path / json_path: The recorded pair (``pd_joint_pos``).
        saved_seeds: Seeds whose demo was stored, in order.
        failed_seeds: Seeds whose plan failed (not stored), with the reason.
        seconds: Wall time of planning and recording (conversion excluded).
        converted_path: The converted ``.h5`` when ``control_mode`` asked for one.
        conversion_seconds: Wall time of the conversion.
        converted_count: Demos that survived the conversion replay.
    """

    env_id: str
    h5_path: Path
    json_path: Path
    saved_seeds: tuple[int, ...]
    failed_seeds: dict[int, str] = field(default_factory=dict)
    seconds: float = 0.0
    converted_path: Path | None = None
    conversion_seconds: float = 0.0
    converted_count: int | None = None

    @property
    def attempts(self) -> int:
        return len(self.saved_seeds) + len(self.failed_seeds)

    @property
    def plan_success_rate(self) -> float:
        """Share of tried seeds whose plan succeeded."""
        return len(self.saved_seeds) / self.attempts if self.attempts else 0.0

    @property
    def demos_per_minute(self) -> float:
        return 60.0 * len(self.saved_seeds) / self.seconds if self.seconds > 0 else 0.0


def default_output_path(out: str | Path, env_id: str) -> Path:
    """``out`` itself when it names an ``.h5`` file, else
    ``out/<env_id>/motionplanning/trajectory.h5`` (the layout of ManiSkill's datasets)."""
    p = Path(out)
    if p.suffix == ".h5":
        return p
    return p / env_id / "motionplanning" / "trajectory.h5"


def generate_demos(
    env_id: str,
    num_demos: int,
    out: str | Path,
    *,
    start_seed: int = 0,
    max_attempts: int | None = None,
    control_mode: str | None = None,
    overwrite: bool = False,
    on_attempt: Callable[[int, bool, int], None] | None = None,
) -> GenerationReport:
    """Run the task's motion-planning solution on seeds ``start_seed, start_seed + 1, …``.

    Args:
        env_id: ManiSkill task id with a solution (:func:`supported_tasks`).
        num_demos: Successful demos to store (≥ 1).
        out: Target ``.h5`` path or a directory (see :func:`default_output_path`).
        start_seed: First reset seed tried.
        max_attempts: Give up after this many seeds (default ``3 * num_demos + 10``).
        control_mode: Also convert the demos to this controller with ManiSkill's
            ``replay_trajectory`` (None or ``pd_joint_pos``: no conversion).
        overwrite: Replace existing target files.
        on_attempt: Called after every seed with ``(seed, stored, stored_so_far)``.

    Raises:
        ValueError: ``num_demos`` < 1, the target exists and ``overwrite`` is False, or
            ``control_mode`` is not one of the robot's controllers (checked before planning).
        DemoGenerationError: The task has no motion-planning solution (the message lists the
            supported ones), or fewer than ``num_demos`` plans succeeded in ``max_attempts``.
        VulkanUnavailableError: SAPIEN found no Vulkan device (the message names the command
            that installs software Vulkan).
        ManiSkillNotInstalledError: The ``[maniskill]`` extra is not installed (the message
            names the command that installs it).
    """
    if num_demos < 1:
        raise ValueError(f"num_demos must be >= 1, got {num_demos}")
    require_maniskill(f"generating demos of {env_id}")
    solutions = motion_planning_solutions()
    if env_id not in solutions:
        raise DemoGenerationError(
            f"no motion-planning solution for {env_id!r}; supported tasks: "
            f"{', '.join(sorted(solutions))}"
        )
    attempts_allowed = max_attempts if max_attempts is not None else 3 * num_demos + 10
    h5_path, json_path = demo_file_pair(default_output_path(out, env_id))
    if not overwrite:
        for p in (h5_path, json_path):
            if p.exists():
                raise ValueError(f"{p} exists; pass overwrite=True (--overwrite) to replace it")

    import gymnasium as gym
    from mani_skill.utils.wrappers.record import RecordEpisode

    solve = solutions[env_id]
    saved: list[int] = []
    failed: dict[int, str] = {}
    start = time.perf_counter()
    with explain_vulkan_errors():
        env = gym.make(
            env_id,
            obs_mode="state",
            control_mode=PLANNER_CONTROL_MODE,
            render_mode="rgb_array",
            sim_backend="physx_cpu",
        )
    supported = list(env.unwrapped.agent.supported_control_modes)  # type: ignore[attr-defined]
    if control_mode is not None and control_mode not in supported:
        env.close()  # before anything is written
        raise ValueError(
            f"control mode {control_mode!r} is not a controller of {env_id}'s robot; "
            f"allowed: {', '.join(supported)}"
        )
    h5_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=h5_path.parent, prefix=".demos-") as tmp:
        env = RecordEpisode(
            env,
            output_dir=tmp,
            trajectory_name=h5_path.stem,
            save_video=False,
            source_type="motionplanning",
            source_desc=(
                "ManiSkill's official motion-planning solution, run offline by bidirpen demos "
                "generate (one demo per reset seed; failed plans skipped)"
            ),
            record_reward=False,
            save_on_reset=False,
        )
        try:
            seed = start_seed
            while len(saved) < num_demos and len(saved) + len(failed) < attempts_allowed:
                ok, reason = _plan_one(solve, env, seed)
                # A failed plan is dropped from the recording buffer, not written.
                env.flush_trajectory(save=ok)
                if ok:
                    saved.append(seed)
                else:
                    failed[seed] = reason
                    logger.info(
                        "%s seed %d: plan failed (%s); trying the next seed", env_id, seed, reason
                    )
                if on_attempt is not None:
                    on_attempt(seed, ok, len(saved))
                seed += 1
        finally:
            env.close()
        seconds = time.perf_counter() - start
        if len(saved) < num_demos:
            raise DemoGenerationError(
                f"{env_id}: only {len(saved)} of {num_demos} plans succeeded in "
                f"{attempts_allowed} attempts (failed seeds: {sorted(failed)})"
            )
        tmp_h5, tmp_json = demo_file_pair(Path(tmp) / h5_path.name)
        converted: Path | None = None
        converted_count: int | None = None
        conversion_seconds = 0.0
        if control_mode is not None and control_mode != PLANNER_CONTROL_MODE:
            tick = time.perf_counter()
            converted_tmp, converted_count = convert_control_mode(tmp_h5, control_mode)
            conversion_seconds = time.perf_counter() - tick
            converted = h5_path.with_name(converted_tmp.name)
        # Move into place only now that everything is complete.
        shutil.move(str(tmp_json), json_path)
        shutil.move(str(tmp_h5), h5_path)
        if converted is not None:
            conv_h5, conv_json = demo_file_pair(Path(tmp) / converted.name)
            shutil.move(str(conv_json), converted.with_suffix(".json"))
            shutil.move(str(conv_h5), converted)
    return GenerationReport(
        env_id=env_id,
        h5_path=h5_path,
        json_path=json_path,
        saved_seeds=tuple(saved),
        failed_seeds=failed,
        seconds=seconds,
        converted_path=converted,
        conversion_seconds=conversion_seconds,
        converted_count=converted_count,
    )


def _plan_one(solve: Callable[..., Any], env: Any, seed: int) -> tuple[bool, str]:
    """Run one solution; ``(stored, reason)``. The planner's prints go to the debug log."""
    buffer = io.StringIO()
    try:
        with contextlib.redirect_stdout(buffer):
            result = solve(env, seed=seed, debug=False, vis=False)
    except Exception as err:  # the planner raises on unreachable poses; that seed just fails
        return False, f"planner error: {err}"
    finally:
        if buffer.getvalue():
            logger.debug("planner output for seed %d: %s", seed, buffer.getvalue().strip())
    if isinstance(result, int) and result == -1:
        return False, "no plan found"
    success = bool(result[-1]["success"].item())
    return success, "" if success else "plan ended without success"


def convert_control_mode(h5_path: Path, control_mode: str) -> tuple[Path, int]:
    """Convert a ``pd_joint_pos`` file with ManiSkill's ``replay_trajectory`` (its own tool).

    Returns:
        ``(path, count)``: the converted ``.h5`` beside the input
        (``<stem>.state.<control_mode>.physx_cpu.h5``) and how many demos it holds (a demo
        whose closed-loop replay in the new controller fails is dropped by the tool).

    Raises:
        DemoGenerationError: The tool saved no demo.
        ManiSkillNotInstalledError: The ``[maniskill]`` extra is not installed.
    """
    require_maniskill(f"converting demos to {control_mode}")
    from mani_skill.trajectory import replay_trajectory

    args = replay_trajectory.Args(
        traj_path=str(h5_path),
        sim_backend="physx_cpu",
        obs_mode="state",
        target_control_mode=control_mode,
        save_traj=True,
    )
    # The tool prints a result line and tqdm bars; the report carries what they say.
    with (
        explain_vulkan_errors(),
        contextlib.redirect_stdout(io.StringIO()),
        contextlib.redirect_stderr(io.StringIO()),
    ):
        replay_trajectory.main(args)
    # The tool names its output after the part of the stem before the first dot.
    base = h5_path.stem.split(".")[0]
    out = h5_path.with_name(f"{base}.state.{control_mode}.physx_cpu.h5")
    if not out.exists():
        raise DemoGenerationError(f"replay_trajectory wrote no {out}")
    import json

    count = len(json.loads(out.with_suffix(".json").read_text()).get("episodes", []))
    if count == 0:
        raise DemoGenerationError(f"no demo survived the conversion to {control_mode}")
    return out, count
