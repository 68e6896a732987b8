#!/usr/bin/env bash
# Installs the third-party Modbus peers that tests/plc_peers.rs runs against:
#   - a Python venv at $REPO/.venv-peers with pymodbus==3.16.1 (the PLC as a server)
#   - opencv-python-headless, numpy, PyYAML in the same venv (they read camera.yaml, camera_info)
#   - mbpoll (the PLC as a client), from Debian's packages if missing
#   - asyncua (an OPC UA client, tests/opcua.rs) in the same venv
# Idempotent and quiet when everything is already there.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
VENV="$REPO/.venv-peers"
PYMODBUS_VERSION="3.16.1"
PY="${PYTHON:-python3}"

have_pymodbus() {
    [ -x "$VENV/bin/python" ] &&
        "$VENV/bin/python" -c "import pymodbus, sys; sys.exit(0 if pymodbus.__version__ == '$PYMODBUS_VERSION' else 1)" 2>/dev/null
}

if ! have_pymodbus; then
    echo "setup-peers: creating $VENV with pymodbus==$PYMODBUS_VERSION"
    if [ ! -x "$VENV/bin/python" ]; then
        if ! "$PY" -m venv "$VENV" 2>/dev/null; then
            # Debian's python3 needs python3-venv for ensurepip.
            if command -v apt-get >/dev/null; then
                apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >/dev/null
            fi
            rm -rf "$VENV"
            "$PY" -m venv "$VENV"
        fi
    fi
    "$VENV/bin/python" -m pip install -q "pymodbus==$PYMODBUS_VERSION"
    printf "*\n" > "$VENV/.gitignore"
    have_pymodbus || { echo "setup-peers: pymodbus import failed in $VENV" >&2; exit 1; }
fi

# tests/calibration_files.rs, in the same venv: OpenCV's Python bindings read
# the camera.yaml that `tiltcam calibrate` writes (cv2.FileStorage), PyYAML
# (what rospy reads camera_info with) its ROS camera_info.
OPENCV_PY_VERSION="5.1.0.95"
NUMPY_VERSION="2.4.6"
PYYAML_VERSION="6.0.3"
have_file_peers() {
    "$VENV/bin/python" -c "import cv2, numpy, yaml, sys; sys.exit(0 if (cv2.__version__, numpy.__version__, yaml.__version__) == ('${OPENCV_PY_VERSION%.*}', '$NUMPY_VERSION', '$PYYAML_VERSION') else 1)" 2>/dev/null
}
if ! have_file_peers; then
    echo "setup-peers: installing opencv-python-headless==$OPENCV_PY_VERSION numpy==$NUMPY_VERSION PyYAML==$PYYAML_VERSION into $VENV"
    "$VENV/bin/python" -m pip install -q "opencv-python-headless==$OPENCV_PY_VERSION" "numpy==$NUMPY_VERSION" "PyYAML==$PYYAML_VERSION"
    have_file_peers || { echo "setup-peers: cv2/yaml import failed in $VENV" >&2; exit 1; }
fi

if ! command -v mbpoll >/dev/null; then
    echo "setup-peers: installing mbpoll (apt)"
    if [ "$(id -u)" -ne 0 ]; then
        echo "setup-peers: mbpoll is missing and needs root to install: sudo apt-get install mbpoll" >&2
        exit 1
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -qq mbpoll >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq mbpoll >/dev/null; }
    command -v mbpoll >/dev/null || { echo "setup-peers: mbpoll install failed" >&2; exit 1; }
fi

# The latency-report tests (tests/report.rs): HdrHistogram's Java reference
# implementation reads our interval log (what HistogramLogAnalyzer uses), and
# rsvg-convert renders the percentile plot.
HDR_JAR=/usr/share/java/hdrhistogram.jar
if [ ! -f "$HDR_JAR" ] || ! command -v java >/dev/null || ! command -v rsvg-convert >/dev/null; then
    echo "setup-peers: installing libhdrhistogram-java, a Java runtime and librsvg2-bin (apt)"
    if [ "$(id -u)" -ne 0 ]; then
        echo "setup-peers: needs root: sudo apt-get install default-jre-headless libhdrhistogram-java librsvg2-bin" >&2
        exit 1
    fi
    export DEBIAN_FRONTEND=noninteractive
    pkgs="default-jre-headless libhdrhistogram-java librsvg2-bin"
    apt-get install -y -qq $pkgs >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq $pkgs >/dev/null; }
    [ -f "$HDR_JAR" ] && command -v java >/dev/null && command -v rsvg-convert >/dev/null || { echo "setup-peers: hdrhistogram/java/rsvg install failed" >&2; exit 1; }
fi

# tests/deploy.rs checks the unit file with systemd-analyze (package systemd).
if ! command -v systemd-analyze >/dev/null; then
    echo "setup-peers: installing systemd (for systemd-analyze verify, apt)"
    if [ "$(id -u)" -ne 0 ]; then
        echo "setup-peers: needs root: sudo apt-get install systemd" >&2
        exit 1
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -qq systemd >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq systemd >/dev/null; }
fi

# tests/metrics_prometheus.rs: Debian's Prometheus server scrapes a running
# demo's /metrics and promtool checks the exposition (package prometheus).
if ! command -v prometheus >/dev/null || ! command -v promtool >/dev/null; then
    echo "setup-peers: installing prometheus (apt)"
    if [ "$(id -u)" -ne 0 ]; then
        echo "setup-peers: needs root: sudo apt-get install prometheus" >&2
        exit 1
    fi
    export DEBIAN_FRONTEND=noninteractive
    # --no-install-recommends: the exporters it recommends are not needed.
    apt-get install -y -qq --no-install-recommends prometheus >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq --no-install-recommends prometheus >/dev/null; }
    command -v prometheus >/dev/null && command -v promtool >/dev/null || { echo "setup-peers: prometheus install failed" >&2; exit 1; }
fi

# tests/web_browser.rs: Playwright (PyPI) drives Debian's headless Chromium;
# no browser download (executable_path=/usr/bin/chromium-headless-shell).
HEADLESS_SHELL=/usr/bin/chromium-headless-shell
if [ ! -x "$HEADLESS_SHELL" ]; then
    echo "setup-peers: installing chromium-headless-shell (apt)"
    if [ "$(id -u)" -ne 0 ]; then
        echo "setup-peers: needs root: sudo apt-get install chromium-headless-shell" >&2
        exit 1
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -qq chromium-headless-shell >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq chromium-headless-shell >/dev/null; }
    [ -x "$HEADLESS_SHELL" ] || { echo "setup-peers: chromium-headless-shell install failed" >&2; exit 1; }
fi
PLAYWRIGHT_VERSION="1.65.2"
have_playwright() {
    "$VENV/bin/python" -c "import importlib.metadata as m, sys; sys.exit(0 if m.version('playwright') == '$PLAYWRIGHT_VERSION' else 1)" 2>/dev/null
}
if ! have_playwright; then
    echo "setup-peers: installing playwright==$PLAYWRIGHT_VERSION into $VENV (no browser download)"
    PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 "$VENV/bin/python" -m pip install -q "playwright==$PLAYWRIGHT_VERSION"
    have_playwright || { echo "setup-peers: playwright import failed in $VENV" >&2; exit 1; }
fi

# tests/opcua.rs: asyncua (FreeOpcUa's Python client and server, PyPI) is the
# OPC UA client nobody here wrote; its `cryptography` dependency makes the
# client certificate for the Basic256Sha256 endpoint.
ASYNCUA_VERSION="2.1.0"
have_asyncua() {
    "$VENV/bin/python" -c "import importlib.metadata as m, sys; sys.exit(0 if m.version('asyncua') == '$ASYNCUA_VERSION' else 1)" 2>/dev/null
}
if ! have_asyncua; then
    echo "setup-peers: installing asyncua==$ASYNCUA_VERSION into $VENV"
    "$VENV/bin/python" -m pip install -q "asyncua==$ASYNCUA_VERSION"
    have_asyncua || { echo "setup-peers: asyncua import failed in $VENV" >&2; exit 1; }
fi
