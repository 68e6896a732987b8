#!/usr/bin/env bash
# Install tiltcam as a system service on the cell's industrial PC (Debian 12):
#   - the system user and group `tiltcam` (no login, home /var/lib/tiltcam), in group video
#   - /usr/bin/tiltcam
#   - /etc/tiltcam/cell.toml (from rt-config/plant-cell.toml unless one is there already)
#   - /var/lib/tiltcam (state and the latency report)
#   - the OPC UA server's certificate and key in /var/lib/tiltcam/pki (`tiltcam opcua-cert`;
#     an existing pair is kept, so clients that trust it keep trusting it)
#   - /etc/systemd/system/tiltcam.service, then `systemctl daemon-reload`
#   - /etc/udev/rules.d/99-tiltcam-camera.rules, then the rules are reloaded
# It does not enable or start the service: check the host first
# (`tiltcam check-system`, deploy/RT-TUNING.md), then `systemctl enable --now tiltcam`.
#
# Usage: deploy/install.sh [--dry-run] [--binary PATH] [--config FILE] [--root DIR]
#   --dry-run      print every command it would run, change nothing (no root needed)
#   --binary PATH  the tiltcam binary (default: $CARGO_TARGET_DIR/release/tiltcam or target/release/tiltcam)
#   --config FILE  the cell's rt-config to install as /etc/tiltcam/cell.toml (default rt-config/plant-cell.toml;
#                  an existing cell.toml is kept)
#   --root DIR     install the files under DIR instead of / (packaging, tests): no user,
#                  no ownership changes, no udev or systemd reload
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dry=0
root=""
binary=""
config="$here/rt-config/plant-cell.toml"

while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) dry=1 ;;
        --binary) binary="${2:?--binary needs a path}"; shift ;;
        --config) config="${2:?--config needs a file}"; shift ;;
        --root) root="${2:?--root needs a directory}"; shift ;;
        -h|--help) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

if [ -z "$binary" ]; then
    for b in "${CARGO_TARGET_DIR:-}/release/tiltcam" "$here/target/release/tiltcam"; do
        if [ -x "$b" ]; then binary="$b"; break; fi
    done
fi
if [ -z "$binary" ] || [ ! -x "$binary" ]; then
    echo "install.sh: no tiltcam binary (build it: cargo build --release, or pass --binary PATH)" >&2
    [ "$dry" -eq 1 ] || exit 1
    binary="${binary:-target/release/tiltcam}"
fi
[ -f "$config" ] || { echo "install.sh: $config: no such config file" >&2; exit 1; }

if [ "$dry" -eq 0 ] && [ -z "$root" ] && [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: needs root (or --dry-run to see what it would do, --root DIR to stage the files)" >&2
    exit 1
fi

# Run a command, or print it under --dry-run.
run() {
    if [ "$dry" -eq 1 ]; then
        printf '+'; printf ' %q' "$@"; printf '\n'
    else
        "$@"
    fi
}

owner=(-o root -g tiltcam)
state_owner=(-o tiltcam -g tiltcam)
if [ -n "$root" ]; then
    owner=(); state_owner=()
fi

# 1. the user
if [ -z "$root" ]; then
    if getent passwd tiltcam >/dev/null; then
        echo "install.sh: user tiltcam exists"
    else
        run useradd --system --user-group --home-dir /var/lib/tiltcam --no-create-home \
            --shell /usr/sbin/nologin --comment "tiltcam vision inclinometer" tiltcam
    fi
    if getent group video >/dev/null || [ "$dry" -eq 1 ]; then
        run usermod --append --groups video tiltcam
    fi
fi

# 2. files
run install -D -m 0755 "$binary" "$root/usr/bin/tiltcam"
run install -d "${owner[@]}" -m 0750 "$root/etc/tiltcam"
if [ -e "$root/etc/tiltcam/cell.toml" ]; then
    echo "install.sh: keeping the existing $root/etc/tiltcam/cell.toml"
else
    run install "${owner[@]}" -m 0640 "$config" "$root/etc/tiltcam/cell.toml"
fi
run install -d "${state_owner[@]}" -m 0750 "$root/var/lib/tiltcam"
run install -D -m 0644 "$here/deploy/tiltcam.service" "$root/etc/systemd/system/tiltcam.service"
run install -D -m 0644 "$here/deploy/99-tiltcam-camera.rules" "$root/etc/udev/rules.d/99-tiltcam-camera.rules"
run install -D -m 0644 "$here/deploy/RT-TUNING.md" "$root/usr/share/doc/tiltcam/RT-TUNING.md"
run install -D -m 0644 "$here/README.md" "$root/usr/share/doc/tiltcam/README.md"
run install -D -m 0644 "$here/rt-config/budget-example.toml" "$root/usr/share/doc/tiltcam/budget-example.toml"

# 3. the OPC UA server's certificate, made by the tiltcam user in [opcua] pki_dir (docs/opcua.md)
if [ -n "$root" ]; then
    run "$root/usr/bin/tiltcam" opcua-cert --config "$root/etc/tiltcam/cell.toml" --pki "$root/var/lib/tiltcam/pki"
else
    run runuser -u tiltcam -- /usr/bin/tiltcam opcua-cert --config /etc/tiltcam/cell.toml
fi

# 4. reload udev and systemd
if [ -z "$root" ]; then
    run udevadm control --reload-rules
    run udevadm trigger --subsystem-match=video4linux
    run systemctl daemon-reload
fi

echo "install.sh: done$([ "$dry" -eq 1 ] && echo ' (dry run: nothing changed)'). Next: tiltcam check-system; systemctl enable --now tiltcam"
