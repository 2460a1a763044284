"""The set-up script's options and the "no Vulkan" error that points at one of them."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from bidirpen_ray.envs.vulkan import (
    INSTALL_COMMAND,
    VulkanUnavailableError,
    explain_vulkan_errors,
)

SETUP = Path(__file__).resolve().parents[2] / "scripts" / "setup.sh"


def setup_sh(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(SETUP), *args], capture_output=True, text=True, timeout=30, check=False
    )


def test_help_lists_every_option_and_installs_nothing() -> None:
    result = setup_sh("--help")
    assert result.returncode == 0
    for option in ("--maniskill", "--slurm", "--dev", "--all", "-h, --help"):
        assert f"\n  {option}  " in result.stdout
    assert "[setup]" not in result.stderr  # no step ran


def test_unknown_option_exits_2_naming_the_allowed_ones() -> None:
    result = setup_sh("--vulkan")
    assert result.returncode == 2
    assert "unknown option --vulkan" in result.stderr
    assert "allowed: --maniskill, --slurm, --dev, --all, --help" in result.stderr


def test_the_vulkan_message_names_an_option_setup_sh_has() -> None:
    assert INSTALL_COMMAND == "bash scripts/setup.sh --maniskill"
    help_text = " ".join(setup_sh("--help").stdout.split())  # the option's lines wrap
    assert "--maniskill the [maniskill] extra (mani-skill, sapien" in help_text
    assert "and software Vulkan (lavapipe" in help_text


@pytest.mark.parametrize(
    "sapien_text",
    [
        "vk::createInstanceUnique: ErrorIncompatibleDriver",
        "failed to find a rendering device",
        "Device does not support feature descriptorBindingPartiallyBound",
    ],
)
def test_sapien_vulkan_errors_become_one_that_names_the_command(sapien_text: str) -> None:
    original = RuntimeError(sapien_text)
    with pytest.raises(VulkanUnavailableError) as caught, explain_vulkan_errors():
        raise original
    assert INSTALL_COMMAND in str(caught.value)
    assert sapien_text in str(caught.value)
    assert caught.value.__cause__ is original


def test_other_errors_pass_unchanged() -> None:
    other = RuntimeError("scene has no actor named 'cube'")
    with pytest.raises(RuntimeError) as caught, explain_vulkan_errors():
        raise other
    assert caught.value is other
    with pytest.raises(ValueError, match="bad seed"), explain_vulkan_errors():
        raise ValueError("bad seed")


def test_nested_blocks_wrap_once() -> None:
    with (
        pytest.raises(VulkanUnavailableError) as caught,
        explain_vulkan_errors(),
        explain_vulkan_errors(),
    ):
        raise RuntimeError("vk::createInstanceUnique: ErrorIncompatibleDriver")
    assert str(caught.value).count(INSTALL_COMMAND) == 1
