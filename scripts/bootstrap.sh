#!/usr/bin/env bash
# Set up everything meshtex needs on a fresh Debian/Ubuntu machine with Python 3.11:
# the headless EGL packages (and, for the tests, redis-server), a virtual environment at .venv with the project, the CPU torch build where
# there is no NVIDIA GPU, and (for the tests) the Khronos glTF validator from the npm registry.
# Safe to run again: each step is skipped when already done.
set -euo pipefail
cd "$(dirname "$0")/.."

want_dev=0
[ "${1:-}" = "--dev" ] && want_dev=1

apt_install() {
    local missing=()
    for pkg in "$@"; do
        dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    echo "bootstrap: installing system packages: ${missing[*]}"
    local sudo=""
    [ "$(id -u)" -ne 0 ] && sudo="sudo"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
}

if command -v dpkg >/dev/null 2>&1; then
    apt_install libegl1 libegl-mesa0 libgl1-mesa-dri
    # the tests' integration tier starts its own redis-server
    # the browser tests drive Debian's chromium through Playwright
    if [ "$want_dev" = 1 ]; then
        apt_install redis-server
        apt_install chromium || apt_install chromium-browser
    fi
fi

PY=${PYTHON:-}
if [ -z "$PY" ]; then
    for cand in python3.11 python3; do
        if command -v "$cand" >/dev/null 2>&1; then PY=$cand; break; fi
    done
fi
[ -n "$PY" ] || { echo "bootstrap: Python 3.11 is required" >&2; exit 1; }

if [ ! -x .venv/bin/python ]; then
    if ! "$PY" -m venv .venv 2>/dev/null; then
        command -v dpkg >/dev/null 2>&1 && apt_install python3-venv
        rm -rf .venv
        "$PY" -m venv .venv
    fi
fi
VPY=.venv/bin/python

stamp=.venv/.meshtex-installed
key="$(cat pyproject.toml scripts/bootstrap.sh | sha256sum | cut -c1-16)-dev$want_dev"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$key" ]; then
    $VPY -m pip install -q --upgrade pip
    if ! $VPY -c "import torch" >/dev/null 2>&1; then
        if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then
            $VPY -m pip install -q "torch>=2.4"          # CUDA build on GPU hosts
        else
            $VPY -m pip install -q "torch==2.13.0"       # CPU build (lies on disk on CI machines)
        fi
    fi
    if [ "$want_dev" = 1 ]; then
        $VPY -m pip install -q -e ".[dev]"
    else
        $VPY -m pip install -q -e .
    fi
    echo "$key" > "$stamp"
fi

if [ "$want_dev" = 1 ] && command -v npm >/dev/null 2>&1 && [ ! -f tools/node/node_modules/gltf-validator/package.json ]; then
    mkdir -p tools/node
    npm install --silent --no-audit --no-fund --prefix tools/node gltf-validator@2.0.0-dev.3.10 >/dev/null
fi

# Blender as a Python module (the current release), for the tests that import a variants GLB in Blender
# (tests/engine/pipeline/test_variants_blender.py) and drive the add-on (tests/clients/test_blender_addon.py).
# Its own virtual environment: the bpy wheel (about 370 MB, 950 MB installed) pins Python 3.11 and numpy<2.
BPY_VERSION=5.0.1
if [ "$want_dev" = 1 ] && [ ! -f "tools/bpy-venv/.meshtex-bpy-$BPY_VERSION" ]; then
    rm -rf tools/bpy-venv
    mkdir -p tools
    "$PY" -m venv tools/bpy-venv
    printf '*\n' > tools/bpy-venv/.gitignore   # keep git from listing the venv
    tools/bpy-venv/bin/python -m pip install -q --upgrade pip
    tools/bpy-venv/bin/python -m pip install -q "bpy==$BPY_VERSION"
    touch "tools/bpy-venv/.meshtex-bpy-$BPY_VERSION"
fi
