"""Every frozen spec a run hands to its components, built here and only here from the
validated :class:`~bidirpen_ray.config.schema.ExperimentConfig` (docs/architecture.md,
"Settings").

The schema holds every default and range check; the specs (:mod:`bidirpen_ray.specs`, the lowest
layer) are what the env wrappers, curricula, connectors, learners and algorithms receive:

* :func:`demo_spec_for` -- the run's demos (file, count; §III.C, §VI.A–C);
* :func:`curriculum_spec_for` -- the curriculum section whole, with the demos and seed (§III.C);
* :func:`learner_spec_for` / :func:`learner_config_dict` / :func:`learner_spec` -- what our
  learners read through RLlib's ``learner_config_dict`` (penalty, switches, β, π_target);
* :func:`kl_target_spec`, :func:`rlpd_demo_spec` -- π_target's fit and RLPD's offline data.

The penalty's spec is the schema's own (:meth:`ExperimentConfig.penalty_spec`): its section *is*
:class:`~bidirpen_ray.specs.PenaltySpec` plus the Table I switch.

RLlib hands a learner its settings through ``AlgorithmConfig.learner_config_dict``, a plain dict
pickled to remote learners. Ours holds one entry, :data:`LEARNER_SPEC_KEY`, whose value is the
typed :class:`~bidirpen_ray.specs.LearnerSpec`; learners read it back with :func:`learner_spec`
and use attributes, never string keys.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from bidirpen_ray.config.demos import (
    demo_env_kwargs,
    demo_path_for,
    run_demo_count,
    uses_kl_target,
)
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.specs import (
    CurriculumSpec,
    DemoSpec,
    KLTargetSpec,
    LearnerSpec,
    curriculum_spec,
    settings_of,
)


def demo_spec_for(exp: ExperimentConfig) -> DemoSpec:
    """The :class:`DemoSpec` of ``exp`` (whether or not anything needs it)."""
    return DemoSpec(
        path=str(demo_path_for(exp)),
        env_id=exp.env.name,
        generate=exp.env.demos is None,
        num_demos=run_demo_count(exp),
        env_kwargs=demo_env_kwargs(exp),
    )


def curriculum_spec_for(exp: ExperimentConfig) -> CurriculumSpec:
    """The curriculum wrapper's :class:`CurriculumSpec` (§III.C, Fig. 6; both task families):
    the experiment's curriculum section whole, with the run's demos and seed."""
    return curriculum_spec(exp.curriculum, demos=demo_spec_for(exp), seed=exp.seed)


def kl_target_spec(exp: ExperimentConfig) -> KLTargetSpec | None:
    """π_target's :class:`KLTargetSpec` (the learner's ``kl_target`` setting), None without β·KL."""
    if not uses_kl_target(exp):
        return None
    return KLTargetSpec(
        demos=demo_spec_for(exp),
        hidden_sizes=tuple(exp.algorithm.hidden_sizes),
        settings=exp.algorithm.kl_target,
    )


def rlpd_demo_spec(exp: ExperimentConfig) -> DemoSpec | None:
    """RLPD's offline dataset (``BidirRLPDConfig.demos``), None without an offline half."""
    if exp.entry.demo_use != "offline_batches" or not exp.reads_own_demos:
        return None
    return demo_spec_for(exp)


#: The one ``learner_config_dict`` key of our learners.
LEARNER_SPEC_KEY = "bidirpen_learner_spec"


def learner_spec_for(exp: ExperimentConfig) -> LearnerSpec:
    """What the learners of ``exp`` read: penalty (β apart), the switches, β, π_target (the
    algorithms' own sections, e.g. PPO-Lagrangian's ``algorithm.lagrangian``, travel whole in
    their RLlib configs)."""
    return LearnerSpec(
        penalty=exp.penalty_spec(),
        bidirectional=exp.curriculum.bidirectional,
        beta=exp.beta,
        kl_target=kl_target_spec(exp),
    )


def learner_config_dict(exp: ExperimentConfig) -> dict[str, LearnerSpec]:
    """``learner_config_dict`` of a run of ``exp``: its :class:`LearnerSpec` under one key."""
    return {LEARNER_SPEC_KEY: learner_spec_for(exp)}


def learner_spec(learner_config: Mapping[str, Any]) -> LearnerSpec:
    """The :class:`LearnerSpec` in an RLlib ``learner_config_dict``.

    Raises:
        SettingsError: ``learner_config`` holds no spec (the algorithm config was not built by
            this package's builders, :func:`bidirpen_ray.runtime.bridge.build_algorithm_config`).
    """
    return settings_of(
        learner_config,
        LEARNER_SPEC_KEY,
        LearnerSpec,
        owner="the learners",
        hint="build the algorithm config with bidirpen_ray.runtime.bridge.build_algorithm_config",
        mapping_name="learner_config_dict",
    )
