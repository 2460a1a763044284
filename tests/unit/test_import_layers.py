"""The package layers of docs/architecture.md "Layers", checked on the source: no import goes
upward.

Every ``import`` / ``from ... import`` of every module under ``bidirpen_ray/`` is read with
:mod:`ast`, wherever it stands: module top, inside a function (lazy imports), or under
``if TYPE_CHECKING:``. A module may import its own layer's modules and any lower layer; an import
of a higher layer, or a cycle between packages of one layer, fails the test with the offending
file and line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "bidirpen_ray"
ROOT = Path(__file__).resolve().parents[2] / PACKAGE

#: Low to high; each entry lists the top-level modules / subpackages of ``bidirpen_ray`` in it.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("__init__", "specs", "penalties", "penalty_inputs", "metrics", "info_keys", "reference"),
    ("envs",),
    ("demos",),
    ("curriculum",),
    ("config",),
    ("connectors",),
    ("algorithms",),
    ("runtime", "evaluation", "training"),
    ("tracking",),
    ("tune",),
    ("cluster",),
    ("cli",),
)

LAYER_OF: dict[str, int] = {unit: rank for rank, units in enumerate(LAYERS) for unit in units}


def _unit(module: str) -> str:
    """The top-level unit (module or subpackage) of a dotted ``bidirpen_ray`` module name."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _module_name(path: Path) -> str:
    relative = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(relative.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, here: str | None = None) -> list[tuple[int, str]]:
    """(line, absolute module) of every ``bidirpen_ray`` import in the file at ``path``.

    ``here``: the file's dotted module name (default: from its place under ``bidirpen_ray/``).
    """
    tree = ast.parse(path.read_text(), filename=str(path))
    here = here or _module_name(path)
    is_package = path.name == "__init__.py"
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.startswith(PACKAGE)]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")
                base = base if is_package else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            if module.startswith(PACKAGE):
                found.append((node.lineno, module))
                # ``from bidirpen_ray import metrics`` imports the module ``bidirpen_ray.metrics``.
                if module == PACKAGE:
                    found += [(node.lineno, f"{PACKAGE}.{a.name}") for a in node.names]
    return found


def _sources() -> list[Path]:
    return sorted(ROOT.rglob("*.py"))


def test_every_unit_has_a_layer() -> None:
    units = {_unit(_module_name(path)) for path in _sources()}
    assert units - set(LAYER_OF) == set(), "add new modules to LAYERS (and docs/architecture.md)"


def test_no_import_goes_to_a_higher_layer() -> None:
    upward = []
    for path in _sources():
        source_unit = _unit(_module_name(path))
        for line, module in _imports(path):
            target_unit = _unit(module)
            if target_unit == "__init__" and module != PACKAGE:
                continue
            if LAYER_OF.get(target_unit, -1) > LAYER_OF[source_unit]:
                upward.append(f"{path.relative_to(ROOT.parent)}:{line} imports {module}")
    assert upward == []


def test_no_cycle_between_units_of_one_layer() -> None:
    edges: dict[str, set[str]] = {}
    for path in _sources():
        source_unit = _unit(_module_name(path))
        for _, module in _imports(path):
            target_unit = _unit(module)
            if target_unit != source_unit and target_unit != "__init__":
                edges.setdefault(source_unit, set()).add(target_unit)

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        for nxt in edges.get(start, ()):
            if nxt == goal or (nxt not in seen and reaches(nxt, goal, seen | {nxt})):
                return True
        return False

    cycles = sorted(u for u in edges if reaches(u, u, {u}))
    assert cycles == []


@pytest.mark.parametrize(
    ("source", "line", "expected"),
    [
        ("from bidirpen_ray.envs import info_keys", 1, "bidirpen_ray.envs"),
        ("from bidirpen_ray import metrics", 1, "bidirpen_ray.metrics"),
        ("def f():\n    import bidirpen_ray.tune.runner\n", 2, "bidirpen_ray.tune.runner"),
        ("if TYPE_CHECKING:\n    from ..config import schema\n", 2, "bidirpen_ray.config"),
        ("from .grid_maze import MOVES", 1, "bidirpen_ray.envs.grid_maze"),
    ],
)
def test_import_reader_sees_every_form(
    tmp_path: Path, source: str, line: int, expected: str
) -> None:
    """The checker itself: top-level, lazy, ``TYPE_CHECKING`` and relative imports."""
    probe = tmp_path / "probe.py"
    probe.write_text(source)
    assert (line, expected) in _imports(probe, here="bidirpen_ray.envs.probe")


def test_algorithm_registry_covers_the_catalogue() -> None:
    """Every name config validation accepts has a builder, and no builder is unreachable."""
    from bidirpen_ray.algorithms.registry import ALGORITHM_BUILDERS
    from bidirpen_ray.config.catalogue import ALGORITHM_NAMES

    assert list(ALGORITHM_BUILDERS) == list(ALGORITHM_NAMES)
