#!/usr/bin/env bash
# Simulate the built-in demo data and run the whole pipeline on it; prints the report's path.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/mergeirl demo "$@"
