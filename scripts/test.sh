#!/usr/bin/env bash
# Run the whole test suite (sets itself up first).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Two workers (MERGEIRL_TEST_WORKERS), one test file each at a time: the reader's coverage
# test reads what the fuzz tests before it in its file recorded.
exec .venv/bin/python -m pytest -n "${MERGEIRL_TEST_WORKERS:-2}" --dist loadfile "$@"
