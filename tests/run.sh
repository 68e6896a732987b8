#!/usr/bin/env bash
# The test command of the README: installs what the tests need (apt packages,
# a Python venv with pymodbus for the PLC stand-in, mbpoll for the PLC's
# client), checks formatting and lints, then builds and runs every test in
# one (release) profile.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
cd "$here"
bash deploy/bootstrap.sh
bash tests/peers/setup-peers.sh
# The appliances the tests start keep iceoryx2's registry in a directory of
# this run's own (rt::channel::ipc_root), not beside other runs' leftovers in /tmp.
export RUNTIME_DIRECTORY="${RUNTIME_DIRECTORY:-$(mktemp -d /tmp/tiltcam-tests.XXXXXX)}"
export TILTCAM_PEER_PYTHON="${TILTCAM_PEER_PYTHON:-$here/.venv-peers/bin/python}"
# Style and lints first: they fail in seconds where the tests take minutes.
command -v rustfmt >/dev/null && cargo clippy --version >/dev/null 2>&1 || rustup component add rustfmt clippy
cargo fmt --check
cargo clippy --release --all-targets -- -D warnings
# Release: the pipeline tests run real frames through real stages.
cargo test --release --no-fail-fast "$@"
