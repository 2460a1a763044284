"""``scripts/setup.sh``'s install stamp: each extra installed once, re-runs do nothing, none lost.

The venv is a fake one: its ``bin/python`` records every ``pip`` call instead of installing, and
reports the modules named in ``FAKE_MISSING`` as absent. So the test runs the real script's
decisions (what to install, when the stamp says it is done) in a second, with no network.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SETUP = REPO / "scripts" / "setup.sh"
HASH = hashlib.sha256((REPO / "pyproject.toml").read_bytes()).hexdigest()

FAKE_PYTHON = """#!/usr/bin/env bash
if [[ "$1" == "-m" && "$2" == "pip" ]]; then echo "${*:3}" >>"$FAKE_LOG"; exit 0; fi
if [[ "$1" == "-c" ]]; then
    shift 2
    for module in "$@"; do [[ " $FAKE_MISSING " == *" $module "* ]] && exit 1; done
fi
exit 0
"""


class FakeVenv:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.log = root / "pip.log"
        (root / "bin").mkdir(parents=True)
        python = root / "bin" / "python"
        python.write_text(FAKE_PYTHON)
        python.chmod(0o755)
        self.missing = ""

    @property
    def stamp(self) -> str:
        return (self.root / ".bidirpen-installed").read_text().strip()

    def setup(self, *args: str) -> tuple[list[str], str]:
        """Run setup.sh; return the project installs it made (``-e`` specs) and its log."""
        before = self.log.read_text().splitlines() if self.log.exists() else []
        env = {
            **os.environ,
            "BIDIRPEN_VENV": str(self.root),
            "BIDIRPEN_SKIP_APT": "1",
            "FAKE_LOG": str(self.log),
            "FAKE_MISSING": self.missing,
        }
        result = subprocess.run(
            ["bash", str(SETUP), *args],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
            env=env,
        )
        assert result.returncode == 0, result.stderr
        calls = self.log.read_text().splitlines()[len(before) :] if self.log.exists() else []
        return [c.split("-e ", 1)[1] for c in calls if " -e " in c], result.stderr


@pytest.fixture
def venv(tmp_path: Path) -> FakeVenv:
    return FakeVenv(tmp_path / "venv")


def test_default_installs_the_project_alone_then_is_up_to_date(venv: FakeVenv) -> None:
    venv.missing = "mani_skill sapien"  # what a default install lacks
    installs, log = venv.setup()
    assert installs == [str(REPO)]
    assert venv.stamp == HASH
    assert "ManiSkill3 tasks need the [maniskill] extra" in log  # the hint
    assert "bash scripts/setup.sh --maniskill" in log
    installs, log = venv.setup()
    assert installs == []
    assert "python environment up to date" in log
    venv.missing = ""
    assert "need the [maniskill] extra" not in venv.setup()[1]  # no hint once it is there


def test_maniskill_adds_the_extra_and_later_runs_keep_it(venv: FakeVenv) -> None:
    venv.setup()
    assert venv.setup("--maniskill")[0] == [f"{REPO}[maniskill]"]
    assert venv.stamp == f"{HASH} maniskill"
    assert venv.setup()[0] == []  # a default run needs nothing the stamp lacks
    assert venv.setup("--maniskill")[0] == []
    assert venv.setup("--dev")[0] == [f"{REPO}[dev,maniskill]"]  # the extra is not dropped
    assert venv.stamp == f"{HASH} dev maniskill"
    installs, log = venv.setup("--all")
    assert installs == []
    assert "up to date (extras: dev maniskill)" in log


def test_all_installs_both_extras_at_once(venv: FakeVenv) -> None:
    assert venv.setup("--all")[0] == [f"{REPO}[dev,maniskill]"]
    assert venv.stamp == f"{HASH} dev maniskill"


def test_a_stamp_is_not_trusted_when_the_extra_is_gone(venv: FakeVenv) -> None:
    venv.setup("--maniskill")
    venv.missing = "sapien"  # e.g. uninstalled by hand after the stamp was written
    assert venv.setup("--maniskill")[0] == [f"{REPO}[maniskill]"]


def test_a_changed_pyproject_reinstalls_with_the_stamped_extras(venv: FakeVenv) -> None:
    venv.setup("--maniskill")
    (venv.root / ".bidirpen-installed").write_text("0123abcd maniskill\n")  # an older pyproject
    assert venv.setup()[0] == [f"{REPO}[maniskill]"]
    assert venv.stamp == f"{HASH} maniskill"
