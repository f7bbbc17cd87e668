#!/usr/bin/env bash
# Build Kardan's wheel, install it into a fresh venv outside the checkout and run it from there:
# `kardan --version`, a `kardan test step` and a `kardan plant step` (what a `pip install` or a
# `pipx install .` user gets; a file missing from the wheel fails here).
#
# Fast on purpose: the wheel is built without its dependencies, and the fresh venv sees the
# checkout's .venv site-packages through a .pth line placed *after* its own, so PySide6, numba,
# scipy ... are not downloaded or copied again while every Kardan file comes from the wheel.
# (A nested .pth in .venv, e.g. the editable install's finder, is not processed that way.)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
py="$here/.venv/bin/python"
tmp="$(mktemp -d "${TMPDIR:-/tmp}/kardan-wheel.XXXXXX")"
trap 'rm -rf "$tmp"' EXIT

"$py" -m pip wheel -q --no-deps -w "$tmp/dist" . >"$tmp/build.log" 2>&1 || { cat "$tmp/build.log" >&2; exit 1; }
wheel="$(ls "$tmp"/dist/kardan-*.whl)"
"$py" -m venv --without-pip "$tmp/venv"
vpy="$tmp/venv/bin/python"
purelib() { "$1" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])'; }
echo "$(purelib "$py")" > "$(purelib "$vpy")/zz-kardan-deps-from-checkout.pth"
"$py" -m pip --python "$vpy" install -q --no-deps --no-index "$wheel"

cd "$tmp"  # nothing of the checkout on the path from here on
export KARDAN_DATA_DIR="$tmp/data" KARDAN_CONFIG_DIR="$tmp/config" QT_QPA_PLATFORM=offscreen
unset PYTHONPATH
kardan="$tmp/venv/bin/kardan"
want="kardan $("$vpy" -c 'import app; print(app.__version__)')"
got="$("$kardan" --version)"
[ "$got" = "$want" ] || { echo "wheel: kardan --version says '$got', expected '$want'" >&2; exit 1; }
"$vpy" - "$(purelib "$vpy")" <<'PY'
import sys
from pathlib import Path

import app, assets, plant, protocol
from assets import asset_path

site = Path(sys.argv[1]).resolve()
for module in (app, assets, plant, protocol):
    where = Path(module.__file__).resolve()
    assert site in where.parents, f"wheel: {module.__name__} imported from {where}, not from the wheel"
for name in ("gimbal.toml", "gimbal-seed-faithful.toml", "icons/kardan.svg", "tests/seed.toml"):
    assert asset_path(*name.split("/")).is_file(), f"wheel: assets/{name} is not in the wheel"
PY
"$kardan" test step --axis pitch --json --no-plot >"$tmp/step.json" 2>"$tmp/step.err" || { cat "$tmp/step.err" >&2; exit 1; }
"$vpy" -c 'import json, sys; d = json.load(open(sys.argv[1])); assert d, "empty metrics"' "$tmp/step.json"
"$kardan" plant step --axis pitch --volts 5 --duration 0.5 > "$tmp/plant.txt"
grep -q "steady speed" "$tmp/plant.txt"
echo "wheel: $(basename "$wheel") installed outside the checkout: $got, test step and plant step ran"
