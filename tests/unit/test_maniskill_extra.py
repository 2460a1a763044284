"""ManiSkill3 and SAPIEN are the optional ``[maniskill]`` extra; the grid maze never imports them.

README command 1 (the grid-maze quickstart) installs the pinned stack without the extra. Its code
paths must not import ``mani_skill`` or ``sapien`` (checked in a fresh interpreter, where this
venv *does* have them, so an import would show in ``sys.modules``), and every ManiSkill path must
fail without the extra with one message naming ``bash scripts/setup.sh --maniskill``. The missing
extra is simulated in-process: ``sys.modules[name] = None`` makes :func:`importlib.util.find_spec`
report the module as absent, as it is in a venv set up without ``--maniskill``.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from click.testing import CliRunner

from bidirpen_ray.cli import main
from bidirpen_ray.envs import maniskill_extra, registry
from bidirpen_ray.envs.maniskill_extra import (
    EXTRA_MODULES,
    ManiSkillNotInstalledError,
    maniskill_installed,
    require_maniskill,
)
from bidirpen_ray.envs.vulkan import INSTALL_COMMAND

REPO = Path(__file__).resolve().parents[2]
PYPROJECT = REPO / "pyproject.toml"
QUICKSTART = REPO / "tune_configs" / "quickstart.yaml"
PICKCUBE = REPO / "tune_configs" / "pickcube.yaml"

#: The cases that need the extra really installed (test.sh's venv has it: setup.sh --all).
needs_extra = pytest.mark.skipif(
    not maniskill_installed(), reason="the [maniskill] extra is not installed in this venv"
)
WITH_AND_WITHOUT_EXTRA = pytest.mark.parametrize(
    "extra_installed",
    [pytest.param(True, marks=needs_extra), False],
    ids=["with-extra", "without-extra"],
)

GRID_PATHS_SCRIPT = textwrap.dedent(
    f"""
    import importlib, pkgutil, sys

    def loaded():
        return sorted(m for m in sys.modules if m.split(".")[0] in {EXTRA_MODULES!r})

    import bidirpen_ray
    for info in pkgutil.walk_packages(bidirpen_ray.__path__, "bidirpen_ray."):
        importlib.import_module(info.name)
    assert not loaded(), ("importing every bidirpen_ray module", loaded())

    from bidirpen_ray.config import load_config
    from bidirpen_ray.training import TrainingRun

    both_on = ["penalty.enabled=true", "curriculum.bidirectional=true"]
    exp = load_config({str(QUICKSTART)!r}, both_on)
    TrainingRun(exp).prepare(check_env=True)
    assert not loaded(), ("the quickstart's demos and training env", loaded())
    print("grid paths ok:", exp.env.name)
    """
)


@pytest.fixture
def without_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    """Hide ``mani_skill`` and ``sapien`` from the import system for one test."""
    for name in EXTRA_MODULES:
        monkeypatch.setitem(sys.modules, name, None)


def _cli(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(main, list(args), terminal_width=200)
    return result.exit_code, result.output


def test_pyproject_keeps_maniskill_out_of_the_default_install() -> None:
    import tomllib

    project = tomllib.loads(PYPROJECT.read_text())["project"]
    names = [dep.split("==")[0].split("[")[0] for dep in project["dependencies"]]
    assert "mani-skill" not in names
    assert "sapien" not in names
    assert project["optional-dependencies"]["maniskill"] == ["mani-skill==3.0.1", "sapien==3.0.3"]


@needs_extra  # without the extra an import of mani_skill would fail, not show in sys.modules
def test_grid_paths_import_neither_maniskill_nor_sapien(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-c", GRID_PATHS_SCRIPT],
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
        cwd=tmp_path,  # the quickstart's BFS demos land under tmp_path/.bidirpen
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "grid paths ok: GridMaze-5x5-v0" in result.stdout


@needs_extra
def test_this_venv_has_the_extra_and_the_fixture_hides_it(without_extra: None) -> None:
    # The tests below rely on the fixture; this one shows it changes the answer.
    assert not maniskill_installed()
    assert maniskill_extra.missing_modules() == EXTRA_MODULES


@needs_extra
def test_require_maniskill_passes_with_the_extra() -> None:
    assert maniskill_installed()
    require_maniskill("env PickCube-v1")  # raises if the venv lacks the extra


def test_require_maniskill_names_what_is_missing_and_the_command(without_extra: None) -> None:
    with pytest.raises(ManiSkillNotInstalledError) as caught:
        require_maniskill("env PickCube-v1")
    text = str(caught.value)
    assert text.startswith("env PickCube-v1 needs ManiSkill3 and SAPIEN, the [maniskill] extra")
    assert "missing modules: mani_skill, sapien" in text
    assert f"`{INSTALL_COMMAND}`" in text
    assert isinstance(caught.value, ImportError)


def test_building_a_maniskill_env_without_the_extra_raises_the_clear_error(
    without_extra: None,
) -> None:
    with pytest.raises(ManiSkillNotInstalledError, match="ManiSkill task PickCube-v1 needs"):
        registry.make_env("PickCube-v1")


def test_demo_generation_without_the_extra_raises_the_clear_error(
    without_extra: None, tmp_path: Path
) -> None:
    from bidirpen_ray.demos.motion_planning import generate_demos

    with pytest.raises(ManiSkillNotInstalledError, match="generating demos of PickCube-v1"):
        generate_demos("PickCube-v1", 1, tmp_path / "demos")
    assert not (tmp_path / "demos").exists()  # refused before anything was written


def test_table_tasks_stay_known_and_other_ids_are_refused_clearly(without_extra: None) -> None:
    assert registry.is_known_env("PickCube-v1")  # a table row: no ManiSkill needed to know it
    assert not registry.is_known_env("PullCube-v1")  # cannot be checked without ManiSkill
    assert "PullCube-v1" not in registry.ENV_REGISTRY
    message = registry.unknown_env_message("PullCube-v1")
    assert "which is not installed here" in message
    assert f"`{INSTALL_COMMAND}`" in message
    assert INSTALL_COMMAND not in registry.unknown_env_message("Nope")  # not an id shape
    with pytest.raises(ManiSkillNotInstalledError, match="env PickCube-v1 needs"):
        registry.require_installed("PickCube-v1")
    registry.require_installed("GridMaze-5x5-v0")  # grid tasks need no extra


@pytest.mark.parametrize(
    "args",
    [
        ["train", "--env", "PickCube-v1", "--no-tracking"],
        ["tune", "--config", str(PICKCUBE), "--no-tracking"],
        ["demos", "generate", "--env", "PickCube-v1", "-n", "1", "--out", "unused"],
    ],
    ids=["train", "tune", "demos-generate"],
)
def test_cli_maniskill_commands_exit_2_naming_the_command(
    args: list[str], without_extra: None
) -> None:
    code, output = _cli(*args)
    assert code == 2, output
    assert "needs ManiSkill3 and SAPIEN, the [maniskill] extra" in output
    assert f"`{INSTALL_COMMAND}`" in output
    assert "Traceback" not in output


def test_cli_unknown_id_without_the_extra_exits_2_naming_the_command(without_extra: None) -> None:
    code, output = _cli("train", "--env", "PullCube-v1", "--no-tracking")
    assert code == 2, output
    assert "unknown env 'PullCube-v1'" in output
    assert f"`{INSTALL_COMMAND}` installs the [maniskill] extra" in output


@WITH_AND_WITHOUT_EXTRA
def test_config_validate_accepts_pickcube_and_says_when_it_cannot_run_here(
    extra_installed: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not extra_installed:
        for name in EXTRA_MODULES:
            monkeypatch.setitem(sys.modules, name, None)
    code, output = _cli("config", "validate", str(PICKCUBE), str(QUICKSTART))
    assert code == 0, output
    assert f"✓ {PICKCUBE}" in output
    assert f"✓ {QUICKSTART}\n" in output  # a grid config never gets the note
    note = "running PickCube-v1 needs the [maniskill] extra, not installed here: "
    note += f"`{INSTALL_COMMAND}`"
    assert (note in output) is not extra_installed


@WITH_AND_WITHOUT_EXTRA
def test_envs_lists_every_task_and_says_when_the_extra_is_missing(
    extra_installed: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not extra_installed:
        for name in EXTRA_MODULES:
            monkeypatch.setitem(sys.modules, name, None)
    code, output = _cli("envs")
    assert code == 0, output
    for name in registry.available_envs():
        assert name in output
    flat = " ".join(output.split())
    note = "need the [maniskill] extra (mani-skill, sapien), which is not installed here"
    assert (note in flat) is not extra_installed
