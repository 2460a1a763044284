"""Load experiment YAML with ``base:`` inheritance and ``--set key=value`` overrides.

Every problem is reported as one :class:`ConfigError` naming the file the bad value came from,
the dotted field path, the value and what is allowed -- before Ray or any simulator starts. The
source of every leaf value is tracked through the merge, so an error caused by a base file, the
leaf file or a command-line override points at the right one.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, get_origin

import yaml
from pydantic import BaseModel, ValidationError

from bidirpen_ray.config.schema import ExperimentConfig

logger = logging.getLogger(__name__)

DEFAULTS_SOURCE = "<defaults>"
OVERRIDE_SOURCE = "--set"


class ConfigError(ValueError):
    """A user error in an experiment configuration; the message is meant for the terminal."""


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> ExperimentConfig:
    """Read ``path`` (with its ``base:`` chain), apply ``overrides`` and validate.

    Args:
        path: YAML file, or None for the built-in defaults only.
        overrides: ``"dotted.key=value"`` strings; the value is parsed as YAML (``1e-3``, ``true``,
            ``[64, 64]``, ``null``).

    Raises:
        ConfigError: unreadable file, YAML syntax, ``base:`` cycle, malformed override, or any
            schema violation (unknown key, wrong type, out-of-range value, unknown name).
    """
    data: dict[str, Any] = {}
    origins: dict[str, str] = {}
    if path is not None:
        data, origins = _load_with_bases(Path(path), chain=())
    for text in overrides:
        key, value = _parse_override(text)
        _set_dotted(data, key, value, origins, f"{OVERRIDE_SOURCE} {text}")
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err, origins, path)) from None


def config_to_yaml(config: ExperimentConfig) -> str:
    """The fully resolved configuration as YAML (loadable again by :func:`load_config`)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)


def _load_with_bases(path: Path, chain: tuple[Path, ...]) -> tuple[dict[str, Any], dict[str, str]]:
    resolved = path.resolve()
    if resolved in chain:
        cycle = " -> ".join(str(p) for p in (*chain, resolved))
        raise ConfigError(f"config error in {path}: 'base' files form a cycle: {cycle}")
    raw = _read_yaml(path)
    bases = raw.pop("base", None)
    if bases is None:
        bases = []
    elif isinstance(bases, str):
        bases = [bases]
    elif not (isinstance(bases, list) and all(isinstance(b, str) for b in bases)):
        raise ConfigError(
            f"config error in {path}: field 'base' = {bases!r} is not allowed: "
            "it must be a file path or a list of file paths (relative to this file)"
        )
    data: dict[str, Any] = {}
    origins: dict[str, str] = {}
    for base in bases:
        base_path = (path.parent / base) if not Path(base).is_absolute() else Path(base)
        base_data, base_origins = _load_with_bases(base_path, (*chain, resolved))
        _deep_merge(data, base_data)
        origins.update(base_origins)
    _deep_merge(data, raw)
    for leaf in _leaf_paths(raw):
        # A value set here hides every origin below it that a base file recorded.
        for key in [k for k in origins if k == leaf or k.startswith(leaf + ".")]:
            del origins[key]
        origins[leaf] = str(path)
    return data, origins


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"config error: file {path} does not exist") from None
    except OSError as err:
        raise ConfigError(f"config error: cannot read {path}: {err.strerror}") from None
    try:
        loaded = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err)
        raise ConfigError(f"config error in {path}{where}: invalid YAML: {problem}") from None
    if loaded is None:
        return {}
    if not isinstance(loaded, dict):
        raise ConfigError(
            f"config error in {path}: the top level must be a mapping of sections "
            f"(env, algorithm, penalty, ...), got {type(loaded).__name__}"
        )
    return loaded


def _deep_merge(target: dict[str, Any], source: Mapping[str, Any]) -> None:
    """Merge ``source`` into ``target``; mappings merge key by key, anything else replaces."""
    for key, value in source.items():
        if isinstance(value, Mapping) and isinstance(target.get(key), dict):
            _deep_merge(target[key], value)
        elif isinstance(value, Mapping):
            target[key] = {}
            _deep_merge(target[key], value)
        else:
            target[key] = value


def _leaf_paths(data: Mapping[str, Any], prefix: str = "") -> list[str]:
    paths: list[str] = []
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            paths.extend(_leaf_paths(value, dotted + "."))
        else:
            paths.append(dotted)
    return paths


def _parse_override(text: str) -> tuple[str, Any]:
    key, sep, value_text = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(
            f"config error in {OVERRIDE_SOURCE} {text!r}: expected 'dotted.key=value', "
            "e.g. --set penalty.omega_f=0.7"
        )
    try:
        value = yaml.safe_load(value_text) if value_text.strip() else None
    except yaml.YAMLError:
        value = value_text
    return key, value


def _set_dotted(
    data: dict[str, Any], key: str, value: Any, origins: dict[str, str], source: str
) -> None:
    node = data
    parts = key.split(".")
    for i, part in enumerate(parts[:-1]):
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        elif not isinstance(child, dict):
            prefix = ".".join(parts[: i + 1])
            raise ConfigError(
                f"config error in {source}: field {prefix!r} = {child!r} is a value, "
                f"not a section, so {key!r} cannot be set"
            )
        node = child
    node[parts[-1]] = value
    for old in [k for k in origins if k == key or k.startswith(key + ".")]:
        del origins[old]
    origins[key] = source


#: Settings that are gone, with what replaced them: a config written for an older version
#: gets this advice instead of a bare "not a known key".
REPLACED_KEYS: dict[str, str] = dict.fromkeys(
    ("algorithm.rlpd.num_demos", "algorithm.dp.num_demos", "algorithm.kl_target.num_demos"),
    "the run has one demo count now: set env.num_demos (every consumer reads the first "
    "env.num_demos demos)",
)


def _format_validation_error(
    err: ValidationError, origins: Mapping[str, str], path: str | Path | None
) -> str:
    lines = []
    for item in err.errors(include_url=False):
        loc = tuple(str(part) for part in item["loc"])
        dotted = ".".join(loc) if loc else "<top level>"
        source = _source_of(dotted, origins, path)
        if item["type"] == "extra_forbidden" and dotted in REPLACED_KEYS:
            lines.append(f"config error in {source}: {dotted} is gone; {REPLACED_KEYS[dotted]}")
            continue
        if item["type"] == "extra_forbidden":
            allowed = _allowed_keys(loc[:-1])
            where = f"'{'.'.join(loc[:-1])}'" if len(loc) > 1 else "the top level"
            lines.append(
                f"config error in {source}: {dotted} is not a known key; "
                f"allowed keys in {where}: {', '.join(allowed)}"
            )
            continue
        message = str(item["msg"]).removeprefix("Value error, ")
        if "input" in item and item["type"] != "missing":
            lines.append(
                f"config error in {source}: {dotted} = {item['input']!r} is not allowed: {message}"
            )
        else:
            lines.append(f"config error in {source}: {dotted}: {message}")
    return "\n".join(lines)


def _source_of(dotted: str, origins: Mapping[str, str], path: str | Path | None) -> str:
    """The file (or override) that set ``dotted``, or set something beneath or above it."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        prefix = ".".join(parts[:i])
        if prefix in origins:
            return origins[prefix]
    below = sorted({src for key, src in origins.items() if key.startswith(dotted + ".")})
    if below:
        return " / ".join(below)
    return str(path) if path is not None else DEFAULTS_SOURCE


def _allowed_keys(loc: tuple[str, ...]) -> list[str]:
    """Field names of the model reached by walking ``loc`` from the top-level schema."""
    model: type[BaseModel] = ExperimentConfig
    parts = list(loc)
    while parts:
        field = model.model_fields.get(parts.pop(0))
        annotation = field.annotation if field is not None else None
        if get_origin(annotation) is dict and parts:
            parts.pop(0)  # a mapping's own key (e.g. a search-space parameter name)
        nested = _model_in(annotation)
        if nested is None:
            return []
        model = nested
    return list(model.model_fields)


def _model_in(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in getattr(annotation, "__args__", ()) or ():
        found = _model_in(arg)
        if found is not None:
            return found
    return None
