#!/usr/bin/env bash
# Installs COLMAP (Debian's 3.8 build: SfM, undistortion and stereo fusion on the CPU) when it is
# missing. Idempotent and instant when `colmap` is already on PATH. The COLMAP tests call the
# binary headless (QT_QPA_PLATFORM=offscreen).
set -euo pipefail
if command -v colmap >/dev/null 2>&1; then
    echo "colmap: $(QT_QPA_PLATFORM=offscreen colmap help 2>/dev/null | head -n 1)"
    exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
        echo "install_colmap.sh: colmap is missing and installing it needs root (apt-get install colmap)" >&2
        exit 1
    fi
fi
echo "colmap: installing from Debian (apt-get install colmap) ..."
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends colmap >/dev/null
command -v colmap >/dev/null 2>&1 || { echo "install_colmap.sh: colmap still not on PATH" >&2; exit 1; }
echo "colmap: $(QT_QPA_PLATFORM=offscreen colmap help 2>/dev/null | head -n 1)"
