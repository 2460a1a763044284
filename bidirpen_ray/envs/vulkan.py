"""SAPIEN's "no Vulkan device" errors, turned into one that names the command which fixes them.

ManiSkill3 (the paper's benchmark, §V) needs a Vulkan device even for state observations: its
actor builders create render materials unconditionally. A machine without a GPU needs software
Vulkan (lavapipe) from Mesa >= 23 (Debian 12's own Mesa 22.3 lacks
``descriptorBindingPartiallyBound``, which SAPIEN requires). The default set-up (README command
1, the grid maze) does not install it; ``bash scripts/setup.sh --maniskill`` does, as root.

SAPIEN raises the error where a scene is first built: :class:`~bidirpen_ray.envs.maniskill.\
ManiSkillEnv`'s constructor, and the motion planner's and ``replay_trajectory``'s own envs in
:mod:`bidirpen_ray.demos.motion_planning`. Each of those wraps the build in
:func:`explain_vulkan_errors`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Final

#: The set-up command that installs software Vulkan (run as root).
INSTALL_COMMAND: Final = "bash scripts/setup.sh --maniskill"

#: Substrings of SAPIEN's errors when it finds no usable Vulkan device (compared lower-case).
_VULKAN_ERROR_MARKERS: Final = (
    "vk::",
    "vulkan",
    "rendering device",
    "ErrorIncompatibleDriver",
    "ErrorInitializationFailed",
    "descriptorBindingPartiallyBound",
)


class VulkanUnavailableError(RuntimeError):
    """SAPIEN found no usable Vulkan device; the message says which command installs one."""


def _debian_codename() -> str:
    try:
        for line in Path("/etc/os-release").read_text().splitlines():
            if line.startswith("VERSION_CODENAME="):
                return line.split("=", 1)[1].strip().strip('"') or "<codename>"
    except OSError:
        pass
    return "<codename>"


def is_vulkan_error(err: BaseException) -> bool:
    """Whether ``err`` is SAPIEN failing to find or use a Vulkan device."""
    text = str(err).lower()
    return any(marker.lower() in text for marker in _VULKAN_ERROR_MARKERS)


def vulkan_help(err: BaseException) -> str:
    """The message of the :class:`VulkanUnavailableError` raised for SAPIEN's error ``err``."""
    codename = _debian_codename()
    return (
        f"ManiSkill/SAPIEN could not create a Vulkan device ({err}). ManiSkill needs Vulkan even "
        "for state observations; on a machine without a GPU install software Vulkan (lavapipe, "
        f"Mesa >= 23) with `{INSTALL_COMMAND}` as root (it adds the {codename}-backports suite "
        "from the machine's own apt sources and installs mesa-vulkan-drivers and libvulkan1 "
        "from it). Check with "
        "`python -c 'import sapien; print(sapien.render.get_device_summary())'`, which should "
        "list llvmpipe as supported."
    )


@contextmanager
def explain_vulkan_errors() -> Iterator[None]:
    """Re-raise a SAPIEN Vulkan error of the block as :class:`VulkanUnavailableError`.

    Other errors, and a :class:`VulkanUnavailableError` from an inner block, pass unchanged.
    """
    try:
        yield
    except VulkanUnavailableError:
        raise
    except RuntimeError as err:
        if is_vulkan_error(err):
            raise VulkanUnavailableError(vulkan_help(err)) from err
        raise
