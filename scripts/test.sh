#!/usr/bin/env bash
# The project's test command: set up (idempotent), lint, type-check, then every test tier.
# Extra arguments go to pytest, e.g. `bash scripts/test.sh tests/unit -x`.
set -euo pipefail
repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo_root"
bash scripts/setup.sh
venv=${BIDIRPEN_VENV:-$repo_root/.venv}

echo "[test] ruff"
"$venv/bin/ruff" check bidirpen_ray tests scripts
"$venv/bin/ruff" format --check bidirpen_ray tests scripts
echo "[test] mypy"
"$venv/bin/mypy"
echo "[test] pytest"
"$venv/bin/python" -m pytest "$@"
