"""Whether the ``[maniskill]`` extra (ManiSkill3 and SAPIEN) is installed; the error when it is not.

The paper's benchmark tasks (§V) run on ManiSkill3, which pulls in SAPIEN, a motion planner,
OpenCV and ffmpeg (41 packages, about 0.8 GiB). The grid maze (§III.A, README command 1) needs
none of it, so the default set-up leaves it out: ``bash scripts/setup.sh --maniskill`` installs
the ``[maniskill]`` extra together with software Vulkan (docs/usage/maniskill-demos.md,
"Installing ManiSkill3").

Every place that imports ``mani_skill`` first calls :func:`require_maniskill`, so a missing extra
is one :class:`ManiSkillNotInstalledError` naming that command, never a bare
``ModuleNotFoundError`` from deep inside a build. The check reads the import path only
(:func:`importlib.util.find_spec`); it imports nothing.
"""

from __future__ import annotations

import sys
from importlib.util import find_spec
from typing import Final

from bidirpen_ray.envs.vulkan import INSTALL_COMMAND

#: The extra's name in pyproject.toml (``pip install -e '.[maniskill]'``).
EXTRA: Final = "maniskill"

#: Top-level modules the extra provides, each of which ManiSkill tasks need.
EXTRA_MODULES: Final = ("mani_skill", "sapien")


class ManiSkillNotInstalledError(ImportError):
    """A ManiSkill3 task, demo tool or task list was asked for without the ``[maniskill]`` extra.

    The message names what needed it, the modules that are missing and the command that installs
    them (:data:`~bidirpen_ray.envs.vulkan.INSTALL_COMMAND`).
    """


def missing_modules() -> tuple[str, ...]:
    """The modules of :data:`EXTRA_MODULES` that this interpreter cannot import."""
    return tuple(name for name in EXTRA_MODULES if find_spec(name) is None)


def maniskill_installed() -> bool:
    """Whether ManiSkill3 and SAPIEN are installed (the ``[maniskill]`` extra)."""
    return not missing_modules()


def not_installed_message(what: str) -> str:
    """The text of :class:`ManiSkillNotInstalledError` for ``what`` (e.g. ``"env PickCube-v1"``)."""
    missing = ", ".join(missing_modules()) or "none"
    return (
        f"{what} needs ManiSkill3 and SAPIEN, the [{EXTRA}] extra, which is not installed in "
        f"{sys.prefix} (missing modules: {missing}); the default set-up installs only what the "
        f"grid maze needs. `{INSTALL_COMMAND}` installs the extra (and, as root, software "
        "Vulkan); ManiSkill tasks need both."
    )


def require_maniskill(what: str) -> None:
    """Raise :class:`ManiSkillNotInstalledError` unless the ``[maniskill]`` extra is installed.

    Args:
        what: What needs ManiSkill, for the message (e.g. ``"env PickCube-v1"``).

    Raises:
        ManiSkillNotInstalledError: ``mani_skill`` or ``sapien`` cannot be imported.
    """
    if missing_modules():
        raise ManiSkillNotInstalledError(not_installed_message(what))
