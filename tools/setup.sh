#!/usr/bin/env bash
# Set up a fresh machine for marted: system libraries, a virtualenv in .venv, the package.
# Idempotent: a second run only checks. Used by tools/test.sh, tools/sim.sh and .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."

# Phidget22's bundled libphidget22.so needs libusb-1.0 from the system.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing libusb-1.0-0 (needed by Phidget22)" >&2
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: libusb-1.0 is missing and apt-get is not available: install libusb-1.0 by hand" >&2
  fi
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.marted-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip setuptools >/dev/null
  .venv/bin/python -m pip install -q -e '.[test]'
  touch "$stamp"
fi
