#!/usr/bin/env bash
# Run Kardan from a fresh clone: installs what it needs on first use, then `kardan ARGS`.
# No arguments opens the main window on the built-in simulated gimbal.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
"$here/scripts/bootstrap.sh"
exec "$here/.venv/bin/kardan" "$@"
