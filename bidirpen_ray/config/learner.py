"""The learners' settings: one frozen :class:`~bidirpen_ray.specs.LearnerSpec` per run.

RLlib hands a learner its settings through ``AlgorithmConfig.learner_config_dict``, a plain dict
that is pickled to remote learners. Ours holds one entry, :data:`LEARNER_SPEC_KEY`, whose value is
the typed spec built once from the validated schema here; learners read it back with
:func:`learner_spec` and use attributes, never string keys. Every default and range check stays in
:mod:`bidirpen_ray.config.schema`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from bidirpen_ray.config.demos import kl_target_spec
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.specs import LearnerSpec, settings_of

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
