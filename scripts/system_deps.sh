#!/usr/bin/env bash
# Install the Debian packages the project needs, only those not installed yet.
# Usage: scripts/system_deps.sh PKG...
set -euo pipefail

if ! command -v dpkg >/dev/null 2>&1; then
    echo "system_deps: no dpkg here (not Debian/Ubuntu); install by hand: $*" >&2
    exit 0
fi

missing=()
for pkg in "$@"; do
    if ! dpkg -s "$pkg" 2>/dev/null | grep -q '^Status: install ok installed'; then
        missing+=("$pkg")
    fi
done
[ "${#missing[@]}" -eq 0 ] && exit 0

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    SUDO="sudo"
fi
echo "system_deps: installing ${missing[*]}" >&2
export DEBIAN_FRONTEND=noninteractive
if ! $SUDO apt-get install -y --no-install-recommends "${missing[@]}"; then
    # A fresh machine may have no package lists yet.
    $SUDO apt-get update
    $SUDO apt-get install -y --no-install-recommends "${missing[@]}"
fi
