#!/usr/bin/env bash
# Make the project runnable on a fresh machine: Debian runtime libraries for Qt (and Xvfb
# for the GUI tests), a venv in .venv, and the package with its dev extras.
# Idempotent and quiet when everything is already there.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"

apt_pkgs=(libglib2.0-0 libegl1 libgl1 libfontconfig1 libxkbcommon0 libdbus-1-3
  xvfb xauth libxkbcommon-x11-0 libxcb-cursor0 libxcb-icccm4 libxcb-image0 libxcb-keysyms1
  libxcb-render-util0 libxcb-render0 libxcb-shape0 libxcb-util1 libxcb-xkb1 libxcb-randr0
  libxcb-xinerama0 libxcb-xfixes0 x11-utils imagemagick socat)
missing=()
if command -v dpkg-query >/dev/null 2>&1; then
  for p in "${apt_pkgs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
fi
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "bootstrap: installing Debian packages: ${missing[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >/dev/null || echo "bootstrap: apt-get update failed; trying the install anyway" >&2
    if ! apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null; then
      # one unknown name must not cost the others: retry one by one
      for p in "${missing[@]}"; do
        apt-get install -y -qq --no-install-recommends "$p" >/dev/null 2>&1 \
          || echo "bootstrap: could not install $p (GUI tests may be skipped)" >&2
      done
    fi
  else
    echo "bootstrap: missing Debian packages (install them as root): ${missing[*]}" >&2
  fi
fi

py="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "bootstrap: creating .venv" >&2
  "$py" -m venv .venv
fi
stamp=.venv/.kardan-installed
want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "bootstrap: installing Python packages into .venv" >&2
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null
  .venv/bin/python -m pip install -q -e ".[dev]"
  # numba compiles the simulator's kernels (20-40 s): with the install, not in the window's
  # first connect (after a pull that changes the plant, that connect compiles them again)
  echo "bootstrap: compiling the simulator's kernels" >&2
  .venv/bin/python -c "from plant.simulator import load_kernels; load_kernels()"
  echo "$want" > "$stamp"
fi
