#!/usr/bin/env bash
# Set up a fresh Debian 12 machine (as root) for hil-bench: system packages that are
# missing, then a virtual environment in .venv with the package and its dev extras.
set -euo pipefail
cd "$(dirname "$0")/.."

PKGS=(build-essential gcc-avr avr-libc simavr libsimavr-dev libelf-dev avrdude
      arduino-core-avr socat python3 python3-venv clang libclang-rt-14-dev
      libgl1 libegl1 libxkbcommon0 libfontconfig1 libglib2.0-0 libdbus-1-3  # Qt offscreen
      procps clang-format)
missing=()
for p in "${PKGS[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "bootstrap: installing ${missing[*]}"
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
# Re-install only when pyproject.toml changed since the last successful install.
stamp=.venv/.hil-bench-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".[dev]"
    touch "$stamp"
fi
# numba's cache of the plant's compiled functions, filled now rather than in the first run
# (the first compile takes about 3 s): a no-op when it is current
.venv/bin/python -c "import hil_bench.lanes as lanes; lanes.warm_up()"
