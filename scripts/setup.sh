#!/usr/bin/env bash
# Create (or update) the project environment in .venv: system packages, then pinned Python packages.
# Idempotent: a second run with nothing changed takes seconds.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "[setup] installing libusb-1.0-0 (needed by open3d)" >&2
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv" >&2
  python3.11 -m venv .venv 2>/dev/null || python3 -m venv .venv
fi

stamp=.venv/.rayinit-installed
want=$(cat requirements.txt requirements-nodeps.txt pyproject.toml | sha1sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing Python packages (first run: a few minutes)" >&2
  # pip warns once per package about this machine's extra local index folders: drop only those lines
  .venv/bin/python -m pip install -q -r requirements.txt 2> >(grep -v "is ignored: it is neither a file" >&2)
  .venv/bin/python -m pip install -q --no-deps -r requirements-nodeps.txt \
    2> >(grep -v "is ignored: it is neither a file" >&2)
  .venv/bin/python -m pip install -q --no-deps -e .
  echo "$want" > "$stamp"
fi
