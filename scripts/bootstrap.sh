#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# One-time (idempotent) set-up for kse on a Debian machine: system packages, a venv, Python deps.
# Called by the Makefile; safe to run again. Set KSE_SKIP_APT=1 to skip the Debian step.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
VENV=${KSE_VENV:-.venv}
STAMP="$VENV/.kse-bootstrap"

# Debian packages: the minimal -dev packages (Debian's libopencv-dev would pull VTK and MPI).
APT_PKGS="build-essential libeigen3-dev libopencv-core-dev libopencv-imgproc-dev libgtest-dev clang-format"
if [ "${KSE_SKIP_APT:-0}" != 1 ] && command -v apt-get >/dev/null 2>&1; then
  missing=""
  for p in $APT_PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
  if [ -n "$missing" ]; then
    echo "[bootstrap] apt-get install$missing"
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $missing
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[bootstrap] creating venv $VENV with $PY"
  "$PY" -m venv "$VENV"
fi
want=$(cat pyproject.toml scripts/bootstrap.sh | sha1sum | cut -c1-16)
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ]; then
  exit 0
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
# CPU build of torch first (a local wheel on these machines); the project accepts torch>=2.4.
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  echo "[bootstrap] pip install torch==2.13.0 (CPU)"
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
fi
echo "[bootstrap] pip install build and test dependencies"
# pybind11 pinned: the generated stubs (python/kse/_core.pyi, tests/python/test_stubs.py) depend on
# the pybind11 the extension is built with
"$VENV/bin/python" -m pip install -q scikit-build-core "pybind11==3.1.0" ninja cmake
"$VENV/bin/python" - <<'PYEOF' > "$VENV/.kse-reqs.txt"
import tomllib
d = tomllib.load(open("pyproject.toml", "rb"))
deps = list(d["project"]["dependencies"])
for extra in ("test", "dev"):
    deps += d["project"].get("optional-dependencies", {}).get(extra, [])
print("\n".join(deps))
PYEOF
"$VENV/bin/python" -m pip install -q -r "$VENV/.kse-reqs.txt"
echo "$want" > "$STAMP"
echo "[bootstrap] done"
