"""The algorithm catalogue: one entry per algorithm, and nothing else branching on a name.

Every algorithm × task-family pair is either accepted by config validation or refused with the
entry's message, which says what would work; the traits that used to be name sets (stateful,
stock, where the penalty is computed) reach the code that reads them; and no module of the
package outside the catalogue and the builder registry compares a value with an algorithm's
name string.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from bidirpen_ray.config import ConfigError, load_config
from bidirpen_ray.config.catalogue import (
    ALGORITHM_NAMES,
    CATALOGUE,
    GRID_MAZE,
    MANISKILL,
    algorithm_entry,
)
from bidirpen_ray.config.schema import AlgorithmSettings
from bidirpen_ray.runtime.bridge import env_config_for
from bidirpen_ray.runtime.sampling_path import uses_lean_sampling

PACKAGE = Path(__file__).resolve().parents[2] / "bidirpen_ray"
#: The two modules allowed to spell algorithm names: the catalogue and the builder registry.
NAME_HOMES = {PACKAGE / "config" / "catalogue.py", PACKAGE / "algorithms" / "registry.py"}
TASKS = {GRID_MAZE: "GridMaze-8x8-v0", MANISKILL: "PushCube-v1"}


def test_entries_are_keyed_by_their_names_and_name_real_sections() -> None:
    sections = set(AlgorithmSettings.model_fields)
    for name, entry in CATALOGUE.items():
        assert entry.name == name
        assert set(entry.sections) <= sections, name
        assert entry.families, name
        assert entry.elsewhere or entry.families == {GRID_MAZE, MANISKILL}, name


def test_an_unknown_name_lists_the_known_ones() -> None:
    with pytest.raises(ValueError, match="allowed: " + ", ".join(ALGORITHM_NAMES)):
        algorithm_entry("ppo2")


def _variant(name: str) -> list[str]:
    # The stock reference rows take no penalty and no curriculum: their one configuration.
    return [] if CATALOGUE[name].stock else ["penalty.enabled=true"]


@pytest.mark.parametrize("family", [GRID_MAZE, MANISKILL])
@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_every_pair_works_or_is_refused_with_what_would(name: str, family: str) -> None:
    overrides = [f"algorithm.name={name}", f"env.name={TASKS[family]}", *_variant(name)]
    if family == MANISKILL:
        overrides.append("env.reward_mode=sparse")
    if CATALOGUE[name].supports(family):
        exp = load_config(None, overrides)
        assert exp.entry is CATALOGUE[name]
    else:
        with pytest.raises(ConfigError) as err:
            load_config(None, overrides)
        assert CATALOGUE[name].elsewhere in str(err.value)
        assert "use a ManiSkill task" in str(err.value)


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_traits_reach_the_bridge_and_the_sampling_path(name: str) -> None:
    entry = CATALOGUE[name]
    family = MANISKILL if MANISKILL in entry.families else GRID_MAZE
    overrides = [f"algorithm.name={name}", f"env.name={TASKS[family]}", *_variant(name)]
    if family == MANISKILL:
        overrides.append("env.reward_mode=sparse")
    exp = load_config(None, overrides)
    assert uses_lean_sampling(exp) is not entry.stateful
    in_env = env_config_for(exp)["penalty"] is not None
    assert in_env is (entry.penalty_site == "env" and exp.penalty.enabled)


def _name_comparisons(path: Path) -> list[tuple[int, str]]:
    """(line, name) of every comparison or membership test against an algorithm name string."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if not isinstance(node, ast.Compare):
            continue
        operands = [node.left, *node.comparators]
        for operand in operands:
            values = (
                operand.elts if isinstance(operand, ast.Tuple | ast.Set | ast.List) else [operand]
            )
            for value in values:
                if isinstance(value, ast.Constant) and value.value in CATALOGUE:
                    found.append((node.lineno, str(value.value)))
    return found


def test_nothing_else_branches_on_an_algorithm_name() -> None:
    offenders = [
        f"{path.relative_to(PACKAGE.parent)}:{line}: compares with {name!r}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if path not in NAME_HOMES
        for line, name in _name_comparisons(path)
    ]
    assert offenders == [], "read the trait from config.catalogue instead:\n" + "\n".join(offenders)
