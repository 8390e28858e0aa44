#!/usr/bin/env bash
# Install astrometry.net (solve-field) and its Tycho-2 index files from Debian,
# for starfusion's optional "astrometry" plate solver. Idempotent: packages
# already installed are left alone and nothing is downloaded twice.
#
#   bash tools/install_astrometry.sh            # solver + index scales 60'-2000' (fields ~2-60 deg, 22 MB)
#   ASTROMETRY_INDEX_PACKAGES="astrometry-data-tycho2" bash tools/install_astrometry.sh   # all Tycho-2 scales
#
# Debian 12 (bookworm) packages astrometry.net 0.93; needs root or sudo.
set -euo pipefail

packages=(astrometry.net ${ASTROMETRY_INDEX_PACKAGES:-astrometry-data-tycho2-10-19})

missing=()
for p in "${packages[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
        missing+=("$p")
    fi
done

if [ ${#missing[@]} -eq 0 ]; then
    echo "astrometry.net: already installed (${packages[*]})"
else
    if ! command -v apt-get >/dev/null 2>&1; then
        echo "error: apt-get not found; install ${missing[*]} with your system's package manager" >&2
        exit 1
    fi
    SUDO=""
    if [ "$(id -u)" -ne 0 ]; then
        if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
            echo "error: run as root (or install sudo) to install ${missing[*]}" >&2
            exit 1
        fi
    fi
    echo "astrometry.net: installing ${missing[*]}"
    # Refresh the package lists only when they are missing or lack the packages.
    if ! apt-cache show "${missing[@]}" >/dev/null 2>&1; then
        $SUDO apt-get update -q
    fi
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${missing[@]}"
fi

command -v solve-field >/dev/null 2>&1 || { echo "error: solve-field still not on PATH" >&2; exit 1; }
n_index=$(ls /usr/share/astrometry/index-*.fits 2>/dev/null | wc -l)
echo "astrometry.net: $(command -v solve-field), ${n_index} index files in /usr/share/astrometry"
