#!/usr/bin/env bash
# Run the whole test suite and the linter from a fresh clone (installs what it needs first),
# then check the installable wheel (scripts/wheel_check.sh: built, installed into a fresh venv
# outside the checkout, `kardan --version`, `kardan test step`, `kardan plant step` from it).
# Extra arguments go to pytest and skip the wheel check, e.g. ./test.sh tests/plant -x
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here"
scripts/bootstrap.sh
echo "== ruff"
.venv/bin/ruff check app protocol plant tests bench assets
echo "== pytest"
.venv/bin/python -m pytest "$@"
if [ $# -eq 0 ]; then
  echo "== wheel"
  scripts/wheel_check.sh
fi
