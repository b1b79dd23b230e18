#!/usr/bin/env bash
# Create .venv/ at the repository root with semslam installed in editable mode.
# Re-running is cheap: the install is skipped when pyproject.toml has not changed.
set -euo pipefail
cd "$(dirname "$0")"
# open3d's wheel links libusb; Debian images often lack it.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "setup: open3d needs libusb-1.0 (Debian/Ubuntu: sudo apt-get install libusb-1.0-0)" >&2
  fi
fi
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.semslam-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
.venv/bin/python -m pip install -q --upgrade pip
# torch/torchvision first, pinned, so pip takes them from the local disk copy.
.venv/bin/python -m pip install -q torch==2.14.1 torchvision==0.29.1
# The test extra brings pytest (CI runs the suite from this venv).
.venv/bin/python -m pip install -q -e ".[test]"
echo "$want" > "$stamp"
