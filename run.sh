#!/usr/bin/env bash
# fluxtrack's two entry points on a fresh machine:
#   ./run.sh demo [ARGS]   closed-loop HIL demo (sim ECU + estimator service), no hardware needed
#   ./run.sh test [ARGS]   the whole test suite: host tiers, then the SocketCAN (vcan) tier
# Creates ./.venv on first use (installs python3-venv through apt when it is missing and we are root).
# `test` as root also installs the vcan tier's QEMU VM (deploy/vcan-vm/install-deps.sh) when the
# kernel has no vcan and the VM is missing; without root it says what to run.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here"
venv="$here/.venv"
py="${PYTHON:-python3}"

ensure_venv() {
  if [ ! -x "$venv/bin/python" ]; then
    if ! "$py" -c 'import ensurepip, venv' >/dev/null 2>&1; then
      if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "run.sh: installing python3-venv (apt)" >&2
        DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >/dev/null
      else
        echo "run.sh: error: python3 has no venv module; run: sudo apt-get install python3-venv" >&2
        exit 2
      fi
    fi
    "$py" -m venv "$venv"
  fi
  # Reinstall only when the project metadata changed since the last install.
  stamp="$venv/.fluxtrack-installed"
  if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    "$venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip
    "$venv/bin/python" -m pip install -q --disable-pip-version-check -e ".[test]"
    touch "$stamp"
  fi
}

cmd="${1:-}"
[ $# -gt 0 ] && shift
case "$cmd" in
  demo)
    ensure_venv
    exec "$venv/bin/fluxtrack" demo "$@"
    ;;
  test)
    ensure_venv
    # as root, install the vcan tier's VM when neither vcan0 nor the VM is there (like python3-venv)
    export FLUXTRACK_INSTALL_VCAN_DEPS="${FLUXTRACK_INSTALL_VCAN_DEPS:-1}"
    exec "$venv/bin/python" tests/run_tiers.py "$@"
    ;;
  *)
    echo "usage: ./run.sh demo [ARGS] | ./run.sh test [PYTEST ARGS]" >&2
    exit 2
    ;;
esac
