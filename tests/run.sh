#!/usr/bin/env bash
# The test command of the README: installs what the tests need (apt packages,
# a Python venv with pymodbus for the PLC stand-in, mbpoll for the PLC's
# client), then builds and runs every test in one (release) profile.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
cd "$here"
bash deploy/bootstrap.sh
bash tests/peers/setup-peers.sh
export TILTCAM_PEER_PYTHON="${TILTCAM_PEER_PYTHON:-$here/.venv-peers/bin/python}"
# Release: the pipeline tests run real frames through real stages.
cargo test --release --no-fail-fast "$@"
