#!/usr/bin/env bash
# Fresh-machine set-up for bidirpen_ray; safe to re-run (every step checks before it acts).
#   1. system packages (as root): software Vulkan (lavapipe, Mesa >= 23 from <codename>-backports)
#      so ManiSkill/SAPIEN can build scenes on a machine without a GPU (shared/MACHINE.md), and
#      Debian's slurm-wlm + munge for the Slurm tests (tests/cluster);
#   2. a virtual environment (default .venv, override with BIDIRPEN_VENV);
#   3. torch's CPU wheel first, then `pip install -e .[dev]`.
# Set BIDIRPEN_SKIP_APT=1 to skip step 1 (e.g. when not root and the packages are present).
set -euo pipefail

repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${BIDIRPEN_VENV:-$repo_root/.venv}
python_bin=${PYTHON:-python3.11}
command -v "$python_bin" >/dev/null 2>&1 || python_bin=python3

log() { printf '[setup] %s\n' "$*" >&2; }

have_lavapipe() {
    # Mesa's lavapipe ICD file plus a Mesa new enough for SAPIEN (descriptorBindingPartiallyBound).
    local ver
    ver=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
    [[ -n "$ver" ]] && dpkg --compare-versions "$ver" ge 23 && dpkg -s libvulkan1 >/dev/null 2>&1
}

have_slurm() {
    command -v slurmctld >/dev/null 2>&1 && command -v slurmd >/dev/null 2>&1 \
        && command -v munged >/dev/null 2>&1 && command -v sbatch >/dev/null 2>&1
}

install_system_packages() {
    if [[ "${BIDIRPEN_SKIP_APT:-0}" == 1 ]]; then
        log "BIDIRPEN_SKIP_APT=1: skipping system packages"
        return
    fi
    if [[ $(id -u) -ne 0 ]] || ! command -v apt-get >/dev/null 2>&1; then
        have_lavapipe || log "not root or no apt-get: install Mesa >= 23 'mesa-vulkan-drivers' and 'libvulkan1' yourself"
        have_slurm || log "not root or no apt-get: tests/cluster's Slurm tests need 'slurm-wlm' and 'munge'"
        return
    fi
    install_slurm
    if have_lavapipe; then
        log "software Vulkan already installed"
        return
    fi
    local codename
    codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
    local target_args=()
    # (Output captured first: `grep -q` closing the pipe early would fail it under pipefail.)
    local policy
    policy=$(apt-cache policy 2>/dev/null || true)
    if [[ -n "$codename" && "$policy" != *"${codename}-backports"* ]]; then
        add_backports_source "$codename"
    fi
    apt-get update -qq
    policy=$(apt-cache policy mesa-vulkan-drivers 2>/dev/null || true)
    if [[ "$policy" == *"${codename}-backports"* ]]; then
        target_args=(-t "${codename}-backports")
    fi
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${target_args[@]}" \
        mesa-vulkan-drivers libvulkan1 >/dev/null
    have_lavapipe || log "warning: Mesa is older than 23; ManiSkill tasks will not build on the CPU"
}

install_slurm() {
    # Debian's Slurm and munge: the cluster tests start real daemons from them (tests/cluster).
    # Their packaged services are not used (the tests write their own configs and keys).
    if have_slurm; then
        log "slurm-wlm and munge already installed"
        return
    fi
    log "installing slurm-wlm and munge"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        slurm-wlm munge >/dev/null
}

add_backports_source() {
    # Derive the backports entry from the machine's own apt sources: same URIs and keyring as the
    # entry that serves the release's own suite (no mirror host is written into this repository).
    local codename=$1 src uris="" signed=""
    for src in /etc/apt/sources.list.d/*.sources; do
        [[ -f "$src" && "$src" != */bidirpen-backports.sources ]] || continue
        # Print "URIs<TAB>Signed-By" of the first deb822 stanza whose Suites list the codename.
        read -r uris signed < <(awk -v s="$codename" '
            function flush() { if (hit && u && !done) { print u "\t" k; done = 1 } hit = 0; u = ""; k = "" }
            /^[[:space:]]*$/ { flush(); next }
            /^URIs:/ { u = $2 }
            /^Signed-By:/ { k = $2 }
            /^Suites:/ { for (i = 2; i <= NF; i++) if ($i == s) hit = 1 }
            END { flush() }' "$src") || true
        if [[ -n "${uris:-}" ]]; then
            log "adding ${codename}-backports from $src"
            {
                echo "Types: deb"
                echo "URIs: $uris"
                echo "Suites: ${codename}-backports"
                echo "Components: main"
                [[ -n "${signed:-}" ]] && echo "Signed-By: $signed"
            } >/etc/apt/sources.list.d/bidirpen-backports.sources
            return
        fi
    done
    if [[ -f /etc/apt/sources.list ]]; then
        uris=$(awk -v s="$codename" '$1 == "deb" && $3 == s {print $2; exit}' /etc/apt/sources.list)
        if [[ -n "$uris" ]]; then
            echo "deb $uris ${codename}-backports main" >/etc/apt/sources.list.d/bidirpen-backports.list
            return
        fi
    fi
    log "no apt source for $codename found; using the distribution's Mesa"
}

install_python_env() {
    if [[ ! -x "$venv/bin/python" ]]; then
        log "creating virtual environment at $venv"
        "$python_bin" -m venv "$venv"
    fi
    local stamp="$venv/.bidirpen-installed" want
    want=$(cat "$repo_root/pyproject.toml" | sha256sum | cut -d' ' -f1)
    if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]] && "$venv/bin/python" -c 'import bidirpen_ray' 2>/dev/null; then
        log "python environment up to date"
        return
    fi
    "$venv/bin/python" -m pip install -q --upgrade pip
    # torch first: the CPU wheel; anything that pulls torch later then finds it satisfied.
    "$venv/bin/python" -m pip install -q "torch==2.13.0"
    "$venv/bin/python" -m pip install -q -e "$repo_root[dev]"
    echo "$want" >"$stamp"
    log "installed bidirpen_ray into $venv"
}

install_system_packages
install_python_env
log "done: activate with 'source $venv/bin/activate'"
