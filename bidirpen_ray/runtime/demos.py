"""Making the experiment's demo file on the driver, once, before anything is built
(docs/method.md "Reference trajectories", paragraph "One demo dataset per experiment").

:mod:`bidirpen_ray.config.demos` says which file and how many demos (pure);
:func:`~bidirpen_ray.demos.cache.ensure_demos` makes, extends and validates the file. This
module joins the two for a validated :class:`~bidirpen_ray.config.schema.ExperimentConfig`.
"""

from __future__ import annotations

from pathlib import Path

from bidirpen_ray.config.demos import env_family, needs_demos
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.config.specs import demo_spec_for
from bidirpen_ray.demos.cache import ensure_demos


def prepare_demos(exp: ExperimentConfig) -> Path | None:
    """Make (first use), extend (too few) and validate the demo file of ``exp`` on the driver;
    None if the run reads no demos.

    An algorithm that learns from the demos' actions (π_target, RLPD's offline half, Diffusion
    Policy, TD-MPC2's replay seed) needs the run's demos in the training controller on
    ManiSkill; the curriculum and the references read states only, so they take any controller.
    The file is read once, with the controller checked on the demos the run uses.

    Raises:
        DemoFileError: The configured file is missing, invalid, holds fewer than
            ``env.num_demos`` demos, or (for an algorithm reading actions) records another
            controller than ``env.control_mode``.
        DemoGenerationError: Generation failed.
    """
    if not needs_demos(exp):
        return None
    reads_actions = exp.reads_own_demos and env_family(exp) == "maniskill"
    return ensure_demos(
        demo_spec_for(exp), control_mode=exp.env.control_mode if reads_actions else None
    )
