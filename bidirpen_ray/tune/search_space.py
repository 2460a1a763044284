"""Search spaces from YAML, and turning one sampled point back into an experiment.

A search space maps dotted fields of :class:`~bidirpen_ray.config.schema.ExperimentConfig`
(``penalty.rho``, ``curriculum.forward_fraction`` …) to a
:class:`~bidirpen_ray.config.schema.Distribution`. :func:`check_search_space` proves, before Ray
starts, that every field exists and that every bound (or choice) is itself a valid value of its
field, so a weight can never be searched below 0. :func:`to_tune_space` gives Ray Tune's sampling
domains (OptunaSearch converts them to Optuna distributions).

A trial's ``config`` is ``{"experiment": <resolved config>, "params": {dotted: value}}``;
:func:`experiment_for` merges the params in and validates. The pseudo-field ``variant`` sets the
two Table I switches at once.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

from pydantic import ValidationError
from ray import tune

from bidirpen_ray.config.loader import ConfigError
from bidirpen_ray.config.schema import VARIANTS, Distribution, ExperimentConfig

#: Pseudo-field of ablation grids: one of the four Table I configurations.
VARIANT_KEY = "variant"


def set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    """``data["a"]["b"] = value`` for ``key = "a.b"``, creating sections as needed."""
    if key == VARIANT_KEY:
        if value not in VARIANTS:
            raise ValueError(f"variant must be one of {list(VARIANTS)}, got {value!r}")
        penalty_on, bidirectional_on = VARIANTS[value]
        set_dotted(data, "penalty.enabled", penalty_on)
        set_dotted(data, "curriculum.bidirectional", bidirectional_on)
        return
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ValueError(f"{key}: {part!r} is a value, not a section")
        node = child
    node[parts[-1]] = value


def experiment_for(base: Mapping[str, Any], params: Mapping[str, Any]) -> ExperimentConfig:
    """The experiment ``base`` (plain data) with ``params`` (dotted keys) applied, validated.

    Raises:
        ValueError: A param names no field or gives it an invalid value.
    """
    data = copy.deepcopy(dict(base))
    for key, value in params.items():
        set_dotted(data, key, value)
    return ExperimentConfig.model_validate(data)


def _field_exists(key: str) -> bool:
    if key == VARIANT_KEY:
        return True
    model: Any = ExperimentConfig
    for part in key.split("."):
        fields = getattr(model, "model_fields", None)
        if fields is None or part not in fields:
            return False
        model = fields[part].annotation
        # Unwrap Optional/Annotated to reach a nested model, if any.
        for arg in getattr(model, "__args__", ()) or ():
            if hasattr(arg, "model_fields"):
                model = arg
    return True


def _probe_values(dist: Distribution) -> list[Any]:
    if dist.type == "choice":
        return list(dist.values or [])
    assert dist.low is not None
    assert dist.high is not None
    if dist.type == "randint":
        return [int(dist.low), int(dist.high) - 1]
    return [dist.low, dist.high]


def check_search_space(exp: ExperimentConfig, source: str) -> None:
    """Every key is a field and every bound / choice a valid value of it.

    Raises:
        ConfigError: One line per problem, naming ``source``, the key and what is allowed.
    """
    problems: list[str] = []
    base = exp.model_dump(mode="json")
    for key, dist in exp.tune.search_space.items():
        where = f"config error in {source}: tune.search_space.{key}"
        if not _field_exists(key):
            problems.append(f"{where}: {key!r} is not a field of the experiment config")
            continue
        if (
            dist.type == "randint"
            and dist.low is not None
            and dist.high is not None
            and int(dist.high) - int(dist.low) < 1
        ):
            problems.append(f"{where}: randint needs high > low (high is exclusive)")
            continue
        for value in _probe_values(dist):
            try:
                experiment_for(base, {key: value})
            except (ValidationError, ValueError) as err:
                reason = _first_reason(err)
                problems.append(
                    f"{where}: {value!r} (a bound or choice) is not a valid {key}: {reason}"
                )
    if problems:
        raise ConfigError("\n".join(problems))


def _first_reason(err: Exception) -> str:
    if isinstance(err, ValidationError):
        first = err.errors()[0]
        return str(first.get("msg", err))
    return str(err)


def to_tune_domain(dist: Distribution) -> Any:
    """The Ray Tune sampling domain of one distribution."""
    if dist.type == "choice":
        return tune.choice(list(dist.values or []))
    assert dist.low is not None
    assert dist.high is not None
    if dist.type == "uniform":
        return tune.uniform(dist.low, dist.high)
    if dist.type == "loguniform":
        return tune.loguniform(dist.low, dist.high)
    if dist.type == "quniform":
        assert dist.q is not None
        return tune.quniform(dist.low, dist.high, dist.q)
    return tune.randint(int(dist.low), int(dist.high))


def to_tune_space(exp: ExperimentConfig) -> dict[str, Any]:
    """``{dotted key: Tune domain}`` of ``exp.tune.search_space``."""
    return {key: to_tune_domain(dist) for key, dist in exp.tune.search_space.items()}
