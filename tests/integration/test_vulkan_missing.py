"""A ManiSkill task on a machine without Vulkan fails with exit 2 and names the set-up command.

The Vulkan loader is pointed at a driver file that does not exist (``VK_ICD_FILENAMES`` /
``VK_DRIVER_FILES``), which is what SAPIEN sees on a machine without a GPU and without software
Vulkan. Each command runs in its own process, so the rest of the run keeps its device.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mani_skill")

from bidirpen_ray.envs.vulkan import INSTALL_COMMAND

BIDIRPEN = Path(sys.executable).with_name("bidirpen")


def without_vulkan(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "VK_ICD_FILENAMES": "/nonexistent/icd.json"}
    env["VK_DRIVER_FILES"] = env["VK_ICD_FILENAMES"]
    return subprocess.run(
        [str(BIDIRPEN), *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        cwd=cwd,
        env=env,
    )


@pytest.mark.parametrize(
    "args",
    [
        ["train", "--env", "PickCube-v1", "--set", "tracking.enabled=false"],
        ["demos", "generate", "--env", "PickCube-v1", "-n", "1", "--out", "demos"],
    ],
    ids=["train", "demos-generate"],
)
def test_command_without_vulkan_names_the_install_command(args: list[str], tmp_path: Path) -> None:
    result = without_vulkan(args, tmp_path)
    output = result.stdout + result.stderr
    assert result.returncode == 2, output[-2000:]
    assert "could not create a Vulkan device" in output
    assert f"`{INSTALL_COMMAND}`" in output
    assert "Traceback" not in output
