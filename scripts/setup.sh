#!/usr/bin/env bash
# Create .venv (once) and install mergeirl with its test extras into it.
# MERGEIRL_EXTRAS (default "test") names the extras, e.g. "test,sumo" for SUMO (docs/sumo.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
EXTRAS=${MERGEIRL_EXTRAS:-test}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
stamp=.venv/.mergeirl-installed-${EXTRAS//,/-}
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".[$EXTRAS]"
    touch "$stamp"
fi
