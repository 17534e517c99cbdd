#!/usr/bin/env bash
# Creates .venv in the project root and installs ulfloc_ns with its test extra. Idempotent.
# nerfstudio 1.1.5 pins gsplat 1.4.0, whose CUDA build fails with torch >= 2.7, so gsplat 1.5.3 goes in
# as a second step (pip then reports the pin as a conflict; splatfacto's calls work with 1.5.3).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test]"
.venv/bin/python -m pip install -q --no-deps gsplat==1.5.3
.venv/bin/python -c "import ulfloc_ns, gsplat; print('ulfloc_ns installed with gsplat', gsplat.__version__)"
