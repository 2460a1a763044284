"""The experiment's one demonstration dataset: which file, how many demos, who needs it
(docs/method.md "Reference trajectories", paragraph "One demo dataset per experiment").

:func:`demo_spec_for` turns the validated schema into the :class:`~bidirpen_ray.specs.DemoSpec`
that every consumer reads -- the curriculum wrapper (reverse starts, references τ*), ``ppo_kl``'s
learner (π_target by behaviour cloning), RLPD (offline buffer), Diffusion Policy (its training
set) and TD-MPC2 (its replay seed) -- each the first ``env.num_demos`` demos of the one file.
Pure: nothing here reads or writes a file; :func:`bidirpen_ray.runtime.demos.prepare_demos`
makes the file on the driver, once, before anything is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bidirpen_ray.config.schema import DEFAULT_GENERATED_DEMOS, ExperimentConfig
from bidirpen_ray.demos.cache import default_demo_path
from bidirpen_ray.envs.registry import get_entry, is_known_env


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


def run_demo_count(exp: ExperimentConfig) -> int | None:
    """``env.num_demos``; unset, all of a user's ``env.demos`` (None) or
    :data:`~bidirpen_ray.config.schema.DEFAULT_GENERATED_DEMOS` generated."""
    if exp.env.num_demos is not None or exp.env.demos is not None:
        return exp.env.num_demos
    return DEFAULT_GENERATED_DEMOS


def uses_kl_target(exp: ExperimentConfig) -> bool:
    """Whether the learner fits π_target for β·KL: β > 0 on the PPO family (the catalogue's
    ``kl_target`` demo use)."""
    return exp.entry.demo_use == "kl_target" and exp.reads_own_demos


def needs_demos(exp: ExperimentConfig) -> bool:
    """Whether training ``exp`` reads demos.

    Reverse starts (``curriculum.bidirectional``), ManiSkill references (penalty on; the grid
    computes its own BFS references), π_target (β > 0 on the PPO family), RLPD's offline half
    (``demo_fraction > 0``) and Diffusion Policy (always) do.
    """
    return (
        exp.curriculum.bidirectional
        or (exp.penalty.enabled and env_family(exp) == "maniskill")
        or exp.reads_own_demos
    )
