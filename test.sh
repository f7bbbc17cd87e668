#!/usr/bin/env bash
# Run the whole test suite and the linter from a fresh clone (installs what it needs first).
# Extra arguments go to pytest, e.g. ./test.sh tests/test_plant -x
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here"
scripts/bootstrap.sh
echo "== ruff"
.venv/bin/ruff check app protocol plant tests bench
echo "== pytest"
.venv/bin/python -m pytest "$@"
