"""The experiment's one demonstration dataset: which file, who needs it (docs/method.md
"Reference trajectories", paragraph "One demo dataset per experiment").

:func:`demo_spec_for` turns the validated schema into the :class:`~bidirpen_ray.specs.DemoSpec`
that the curriculum wrapper (reverse starts, references τ*), ``ppo_kl``'s learner (π_target by
behaviour cloning) and RLPD (offline buffer) all read; :func:`prepare_demos` makes the file on
the driver, once, before anything is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bidirpen_ray.config.catalogue import DemoUse
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.demos.cache import default_demo_path, ensure_demos
from bidirpen_ray.demos.maniskill_format import DemoFileError, load_demos
from bidirpen_ray.envs.registry import get_entry, is_known_env
from bidirpen_ray.specs import DemoSpec, KLTargetSpec

#: The setting that says how many demos each demo use takes from the file.
DEMO_COUNT_FIELD: dict[DemoUse, str] = {
    "kl_target": "kl_target.num_demos",
    "offline_batches": "rlpd.num_demos",
    "imitation": "dp.num_demos",
    "replay_seed": "tdmpc2.seed_demos",
}


def env_family(exp: ExperimentConfig) -> str:
    """``grid_maze`` or ``maniskill``: the adapter family of ``exp.env.name``."""
    is_known_env(exp.env.name)  # a ManiSkill id outside the table gets its row
    return get_entry(exp.env.name).family


def demo_env_kwargs(exp: ExperimentConfig) -> dict[str, Any]:
    """The env kwargs the demos depend on: the grid's start and observation options, or
    ManiSkill's controller (the demos' actions must be in the training controller)."""
    if env_family(exp) == "grid_maze":
        return {
            "random_start": exp.env.random_start,
            "min_start_distance": exp.env.min_start_distance,
            "observation": exp.env.observation,
        }
    return {"control_mode": exp.env.control_mode}


def demo_path_for(exp: ExperimentConfig) -> Path:
    """The ``.h5`` every demo consumer of ``exp`` reads: ``env.demos`` or the cached default."""
    if exp.env.demos is not None:
        return Path(exp.env.demos)
    return default_demo_path(exp.env.demo_dir, exp.env.name, demo_env_kwargs(exp))


def with_absolute_demo_paths(exp: ExperimentConfig) -> ExperimentConfig:
    """``exp`` with a relative ``env.demos`` / ``env.demo_dir`` resolved against this process's
    working folder (the driver's).

    Tune runs every trial in a working folder of its own, so a relative path names another file
    there: each trial regenerated the demos the driver had just made (minutes per ManiSkill
    trial), and a relative ``env.demos`` was not found at all.
    """
    env = {"demo_dir": str(Path(exp.env.demo_dir).resolve())}
    if exp.env.demos is not None:
        env["demos"] = str(Path(exp.env.demos).resolve())
    return exp.model_copy(update={"env": exp.env.model_copy(update=env)})


def demo_spec_for(exp: ExperimentConfig) -> DemoSpec:
    """The :class:`DemoSpec` of ``exp`` (whether or not anything needs it)."""
    return DemoSpec(
        path=str(demo_path_for(exp)),
        env_id=exp.env.name,
        generate=exp.env.demos is None,
        generate_count=exp.env.num_demos,
        env_kwargs=demo_env_kwargs(exp),
    )


def uses_kl_target(exp: ExperimentConfig) -> bool:
    """Whether the learner fits π_target for β·KL: β > 0 on the PPO family (the catalogue's
    ``kl_target`` demo use)."""
    return exp.entry.demo_use == "kl_target" and exp.reads_own_demos


def kl_target_spec(exp: ExperimentConfig) -> KLTargetSpec | None:
    """π_target's :class:`KLTargetSpec` (the learner's ``kl_target`` setting), None without β·KL."""
    if not uses_kl_target(exp):
        return None
    kl = exp.algorithm.kl_target
    return KLTargetSpec(
        demos=demo_spec_for(exp),
        num_demos=kl.num_demos,
        hidden_sizes=tuple(exp.algorithm.hidden_sizes),
        bc_epochs=kl.bc_epochs,
        bc_lr=kl.bc_lr,
    )


def rlpd_demo_spec(exp: ExperimentConfig) -> DemoSpec | None:
    """RLPD's offline dataset (``BidirRLPDConfig.demos``), None without an offline half."""
    if exp.entry.demo_use != "offline_batches" or not exp.reads_own_demos:
        return None
    return demo_spec_for(exp)


def _consumer_counts(exp: ExperimentConfig) -> dict[str, int]:
    """Demos each consumer takes from the file, by the config field that sets it."""
    if not exp.reads_own_demos:
        return {}
    field = DEMO_COUNT_FIELD[exp.entry.demo_use]
    section, _, name = field.partition(".")
    return {f"algorithm.{field}": int(getattr(getattr(exp.algorithm, section), name))}


def needs_demos(exp: ExperimentConfig) -> bool:
    """Whether training ``exp`` reads demos.

    Reverse starts (``curriculum.bidirectional``), ManiSkill references (penalty on; the grid
    computes its own BFS references), π_target (β > 0 on the PPO family), RLPD's offline half
    (``demo_fraction > 0``) and Diffusion Policy (always) do.
    """
    return (
        exp.curriculum.bidirectional
        or (exp.penalty.enabled and env_family(exp) == "maniskill")
        or bool(_consumer_counts(exp))
    )


def prepare_demos(exp: ExperimentConfig) -> Path | None:
    """Make (first use) and validate the demo file of ``exp`` on the driver; None if unused.

    Raises:
        DemoFileError: The configured file is missing or invalid.
        DemoGenerationError: Generation failed.
    """
    if not needs_demos(exp):
        return None
    path = ensure_demos(demo_spec_for(exp))
    counts = _consumer_counts(exp)
    if counts:
        # The consumers replay the demos' actions in the training controller (ManiSkill).
        control_mode = exp.env.control_mode if env_family(exp) == "maniskill" else None
        available = len(
            load_demos(path, env_id=exp.env.name, control_mode=control_mode).trajectories
        )
        for field, wanted in counts.items():
            if wanted > available:
                raise DemoFileError(
                    f"{path}: {field} = {wanted}, but the file holds {available} demos; lower "
                    "it, or raise env.num_demos and delete the cached file to regenerate it"
                )
    return path
