#!/usr/bin/env bash
# The project's test command: the full set-up (idempotent; as root it also installs software
# Vulkan for the ManiSkill tests and Slurm + munge for tests/cluster), lint, type-check, then every
# test tier.
# Extra arguments go to pytest, e.g. `bash scripts/test.sh tests/unit -x`.
set -euo pipefail
repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo_root"
bash scripts/setup.sh --all
venv=${BIDIRPEN_VENV:-$repo_root/.venv}

echo "[test] ruff"
"$venv/bin/ruff" check bidirpen_ray tests scripts
"$venv/bin/ruff" format --check bidirpen_ray tests scripts
echo "[test] mypy"
"$venv/bin/mypy"
echo "[test] pytest"
"$venv/bin/python" -m pytest "$@"
