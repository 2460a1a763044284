#!/usr/bin/env bash
# Set-up for bidirpen_ray; safe to re-run (every step checks before it acts). See --help.
#   default      what the quickstart (README command 1, the grid maze) needs: a virtual
#                environment with the pinned stack, torch's CPU wheel first; no ManiSkill, no
#                system packages;
#   --maniskill  + the [maniskill] extra (ManiSkill3, SAPIEN) and software Vulkan via apt
#                (ManiSkill/SAPIEN need a Vulkan device even for state observations; lavapipe
#                from Mesa >= 23, Debian 12's own 22.3 is too old);
#   --slurm      + Debian's slurm-wlm and munge via apt (tests/cluster, docs/usage/cluster.md);
#   --dev        + the [dev] extra (pytest, ruff, mypy);
#   --all        all of them: the test command (scripts/test.sh, what CI runs as root).
set -euo pipefail

repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${BIDIRPEN_VENV:-$repo_root/.venv}
python_bin=${PYTHON:-python3.11}
command -v "$python_bin" >/dev/null 2>&1 || python_bin=python3

log() { printf '[setup] %s\n' "$*" >&2; }

usage() {
    cat <<'EOF'
Usage: bash scripts/setup.sh [--maniskill] [--slurm] [--dev] [--all] [-h|--help]

Sets up this machine for bidirpen_ray; safe to re-run (every step checks before it acts).
With no option it installs what the quickstart (README command 1, the grid-maze job) needs and
nothing more: a virtual environment with the pinned Python stack (torch's CPU wheel first),
without ManiSkill3 and SAPIEN.

Options (each adds to the default; combine them freely):
  --maniskill  the [maniskill] extra (mani-skill, sapien: ManiSkill3 tasks and their demos) and
               software Vulkan (lavapipe: mesa-vulkan-drivers + libvulkan1, Mesa >= 23 from the
               <codename>-backports suite) via apt, as root. ManiSkill3 tasks need a Vulkan
               device even for state observations; a machine with a GPU driver has one already.
  --slurm      Debian's slurm-wlm and munge via apt, as root: the Slurm tests (tests/cluster)
               and trying cluster/ on one machine. A Slurm site brings its own.
  --dev        the developer tools: the [dev] extra (pytest, hypothesis, ruff, mypy).
  --all        all three: what the test command (bash scripts/test.sh) installs.
  -h, --help   print this text and exit.

Environment:
  BIDIRPEN_VENV=DIR    the virtual environment (default: <repo>/.venv)
  PYTHON=EXE           the interpreter that creates it (default: python3.11, else python3)
  BIDIRPEN_SKIP_APT=1  skip the apt steps of --maniskill / --slurm (packages already present;
                       --maniskill still installs the [maniskill] extra)
EOF
}

want_vulkan=0
want_maniskill=0
want_slurm=0
want_dev=0
for arg in "$@"; do
    case "$arg" in
    --maniskill) want_vulkan=1 want_maniskill=1 ;;
    --slurm) want_slurm=1 ;;
    --dev) want_dev=1 ;;
    --all) want_vulkan=1 want_maniskill=1 want_slurm=1 want_dev=1 ;;
    -h | --help)
        usage
        exit 0
        ;;
    *)
        printf 'setup.sh: unknown option %q; allowed: --maniskill, --slurm, --dev, --all, --help\n' \
            "$arg" >&2
        exit 2
        ;;
    esac
done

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

apt_updated=0
apt_update_once() {
    if [[ $apt_updated -eq 0 ]]; then
        apt-get update -qq
        apt_updated=1
    fi
}

install_system_packages() {
    # Only what was asked for: the default set-up touches no system package.
    if [[ $want_vulkan -eq 0 && $want_slurm -eq 0 ]]; then
        return
    fi
    if [[ "${BIDIRPEN_SKIP_APT:-0}" == 1 ]]; then
        log "BIDIRPEN_SKIP_APT=1: skipping system packages"
        return
    fi
    if [[ $(id -u) -ne 0 ]] || ! command -v apt-get >/dev/null 2>&1; then
        if [[ $want_vulkan -eq 1 ]] && ! have_lavapipe; then
            log "not root or no apt-get: install Mesa >= 23 'mesa-vulkan-drivers' and 'libvulkan1' yourself"
        fi
        if [[ $want_slurm -eq 1 ]] && ! have_slurm; then
            log "not root or no apt-get: tests/cluster's Slurm tests need 'slurm-wlm' and 'munge'"
        fi
        return
    fi
    if [[ $want_slurm -eq 1 ]]; then
        install_slurm
    fi
    if [[ $want_vulkan -eq 1 ]]; then
        install_vulkan
    fi
}

install_slurm() {
    # Debian's Slurm and munge: the cluster tests start real daemons from them (tests/cluster).
    # Their packaged services are not used (the tests write their own configs and keys).
    if have_slurm; then
        log "slurm-wlm and munge already installed"
        return
    fi
    log "installing slurm-wlm and munge"
    apt_update_once
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        slurm-wlm munge >/dev/null
}

install_vulkan() {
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
        apt_updated=0 # a new source: the index must be read again
    fi
    apt_update_once
    policy=$(apt-cache policy mesa-vulkan-drivers 2>/dev/null || true)
    if [[ "$policy" == *"${codename}-backports"* ]]; then
        target_args=(-t "${codename}-backports")
    fi
    log "installing software Vulkan (mesa-vulkan-drivers, libvulkan1)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${target_args[@]}" \
        mesa-vulkan-drivers libvulkan1 >/dev/null
    have_lavapipe || log "warning: Mesa is older than 23; ManiSkill tasks will not build on the CPU"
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

# Modules each extra provides: a stamp that names an extra is trusted only while they import.
extra_modules() {
    case "$1" in
    dev) echo pytest ruff mypy ;;
    maniskill) echo mani_skill sapien ;;
    esac
}

have_modules() {
    # True if the venv's interpreter finds every module named (find_spec: nothing is imported).
    "$venv/bin/python" -c '
import importlib.util, sys
sys.exit(any(importlib.util.find_spec(m) is None for m in sys.argv[1:]))' "$@" 2>/dev/null
}

install_python_env() {
    if [[ ! -x "$venv/bin/python" ]]; then
        log "creating virtual environment at $venv"
        "$python_bin" -m venv "$venv"
    fi
    # The stamp holds the pyproject hash and the extras installed ("<hash> dev maniskill"): a run
    # whose extras are all in a stamp of the same hash has nothing to do; any other run installs
    # the extras it asks for plus those of the stamp (a re-install keeps what is there current).
    local stamp="$venv/.bidirpen-installed" want have_hash="" have_extras="" extra modules=""
    local wanted=() installed=()
    want=$(sha256sum <"$repo_root/pyproject.toml" | cut -d' ' -f1)
    [[ -f "$stamp" ]] && read -r have_hash have_extras <"$stamp"
    read -r -a installed <<<"$have_extras"
    [[ $want_dev -eq 1 ]] && wanted+=(dev)
    [[ $want_maniskill -eq 1 ]] && wanted+=(maniskill)
    local missing=0
    for extra in ${wanted[@]+"${wanted[@]}"}; do
        [[ " $have_extras " == *" $extra "* ]] || missing=1
        modules+=" $(extra_modules "$extra")"
    done
    # shellcheck disable=SC2086 # word splitting of the module list is intended
    if [[ "$have_hash" == "$want" && $missing -eq 0 ]] \
        && "$venv/bin/python" -c 'import bidirpen_ray' 2>/dev/null && have_modules $modules; then
        log "python environment up to date${have_extras:+ (extras: $have_extras)}"
        return
    fi
    local extras
    extras=$(printf '%s\n' ${wanted[@]+"${wanted[@]}"} ${installed[@]+"${installed[@]}"} \
        | sort -u | paste -sd, -)
    local spec="$repo_root${extras:+[$extras]}"
    "$venv/bin/python" -m pip install -q --upgrade pip
    # torch first: the CPU wheel; anything that pulls torch later then finds it satisfied.
    "$venv/bin/python" -m pip install -q "torch==2.13.0"
    # The extras go in with the project, never alone: pip then resolves them against its pins
    # (numpy < 2 for mplib; a bare `pip install mani-skill` would upgrade numpy to 2.x).
    "$venv/bin/python" -m pip install -q -e "$spec"
    echo "$want${extras:+ ${extras//,/ }}" >"$stamp"
    log "installed bidirpen_ray${extras:+[$extras]} into $venv"
}

install_system_packages
install_python_env
if [[ $want_maniskill -eq 0 ]] && ! have_modules $(extra_modules maniskill); then
    log "ManiSkill3 tasks need the [maniskill] extra and, without a GPU, software Vulkan: bash scripts/setup.sh --maniskill (as root)"
elif [[ $want_vulkan -eq 0 ]] && ! have_lavapipe; then
    log "ManiSkill3 tasks on a machine without a GPU need software Vulkan: bash scripts/setup.sh --maniskill (as root)"
fi
log "done: activate with 'source $venv/bin/activate'"
