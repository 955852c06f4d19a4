#!/usr/bin/env bash
# Idempotent setup of the QEMU microVM for the SocketCAN (vcan) test tier (Debian/Ubuntu, root):
# installs qemu-system-x86 + busybox-static (+ tools), then downloads the newest generic
# amd64 Debian kernel image with apt-get download and builds the initramfs, cached in
# ${FLUXTRACK_VM_CACHE:-/var/cache/fluxtrack/vcan-vm}.  Cheap when everything is there.
#
#   bash deploy/vcan-vm/install-deps.sh            # install + build (skips what is done)
#   FLUXTRACK_VM_KERNEL_PKG=linux-image-6.1.0-58-amd64-unsigned bash deploy/vcan-vm/install-deps.sh
#
# Exit status 0 on success; non-zero if packages or the kernel cannot be had (the tier then
# reports "prerequisites missing" and is skipped, it does not fail the build).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
export DEBIAN_FRONTEND=noninteractive

need=()
command -v qemu-system-x86_64 >/dev/null || need+=(qemu-system-x86)
# busybox-static conflicts with (replaces) the dynamic busybox package
if ! { [ -x /bin/busybox ] && dpkg-query -W -f='${Status}' busybox-static 2>/dev/null | grep -q "ok installed"; }; then
  need+=(busybox-static)
fi
command -v xz >/dev/null || need+=(xz-utils)
command -v dpkg-deb >/dev/null || need+=(dpkg)
command -v ip >/dev/null || need+=(iproute2)
command -v modprobe >/dev/null || need+=(kmod)   # "modprobe vcan" for the direct tier
command -v python3 >/dev/null || need+=(python3)

if [ "${#need[@]}" -gt 0 ]; then
  if [ "$(id -u)" != 0 ]; then
    echo "install-deps: need root to install: ${need[*]}" >&2
    exit 3
  fi
  echo "install-deps: apt-get install ${need[*]}" >&2
  apt-get update -qq
  # --no-install-recommends: qemu-system-x86 would otherwise pull in a GUI stack
  apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

# apt-cache needs package lists for the kernel lookup
if ! apt-cache search --names-only '^linux-image-.*-amd64-unsigned$' 2>/dev/null | grep -q .; then
  apt-get update -qq
fi
python3 "$here/build.py"
