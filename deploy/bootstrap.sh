#!/usr/bin/env bash
# Installs what building tiltcam needs on Debian 12 (idempotent, quiet when done):
# OpenCV's development files and clang (the opencv crate generates its bindings
# with libclang, and needs the clang binary itself).
set -euo pipefail
need=()
for p in libopencv-dev clang libclang-dev pkg-config; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
    echo "bootstrap: installing ${need[*]} (apt)" >&2
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi
command -v cargo >/dev/null || { echo "bootstrap: cargo not found: install Rust (https://rustup.rs), 1.89 or newer" >&2; exit 1; }
