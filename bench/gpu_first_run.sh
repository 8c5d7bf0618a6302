#!/usr/bin/env bash
# The first GPU run on a CUDA host, air-gapped or not, from the checkout with what
# bench/gpu_host_prepare.py put beside it (.whl/: the project's and its dependencies' wheels for
# CPython 3.12; .gl/: Debian's EGL loader packages). Nothing is fetched from a network.
#
#   bash bench/gpu_first_run.sh [--dry-run] [OUT_DIR]     # default: $OUT, else bench/out
#
# Set-up (not timed against the steps): Python >= 3.11 ($PYTHON, else python3); a virtual environment
# ($GPU_VENV, default .gpu-venv) over the host's site packages, so the host's CUDA torch stays (torch
# is never installed or replaced here); the wheels installed offline (--no-index --find-links "$WHL");
# the EGL loader unpacked from .gl/ when the host has no libEGL.so.1, pointed at the NVIDIA vendor
# file when there is one. What is missing is said by name, and the run stops.
#
# Then the steps, each under its timeout (540 s in all, within the 10 minutes of one H100), each
# result written to OUT_DIR/gpu_first_run.json as soon as it ends:
#   gpu_tests   120 s  the gpu-marked tests (a run in which no test ran fails)
#   benchmark   300 s  full-size random-weight SD2-depth: standard at 8 and 16 views, draft, and
#                      standard under a 40 GiB budget, on a mesh that needs fill views
#   throughput   60 s  bench_throughput.py on the GPU (T1, T4 through meshtex serve)
#   real         60 s  when SD2-depth resolves offline: one real-weights job, its pictures and metrics
#
# --dry-run: the same set-up and steps on the CPU with the tiny sizes (the test suite runs it).
# --install-only: the set-up alone (the test suite checks the offline install with it).
# GPU_WHEELS and GPU_DEBS name other folders than .whl and .gl.
set -uo pipefail
cd "$(dirname "$0")/.."
DRY=0
INSTALL_ONLY=0
while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) DRY=1; shift ;;
        --install-only) INSTALL_ONLY=1; shift ;;
        *) break ;;
    esac
done
OUT_DIR=${1:-${OUT:-bench/out}}
mkdir -p "$OUT_DIR"
OUT_DIR=$(cd "$OUT_DIR" && pwd)
LOG="$OUT_DIR/gpu_first_run.log"
REPORT="$OUT_DIR/gpu_first_run.json"
: >"$LOG"
say() { echo "gpu_first_run: $*" | tee -a "$LOG"; }
stop() { say "$*"; exit 2; }

# 0. Python and the GPU
PY=${PYTHON:-python3}
command -v "$PY" >/dev/null 2>&1 || stop "missing: $PY (Python >= 3.11; set PYTHON to another)"
"$PY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' ||
    stop "Python >= 3.11 is needed; $PY is $("$PY" -V 2>&1)"
if [ "$DRY" = 0 ] && ! { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; }; then
    stop "no NVIDIA GPU on this host (nvidia-smi fails); --dry-run runs the same steps on the CPU"
fi

# 1. a virtual environment over the host's site packages: the host's torch is the one used
VENV=${GPU_VENV:-.gpu-venv}
if [ ! -x "$VENV/bin/python" ]; then
    say "making $VENV (with the host's site packages)"
    "$PY" -m venv --system-site-packages "$VENV" >>"$LOG" 2>&1 ||
        stop "missing: the venv module of $PY (Debian: python3-venv); could not make $VENV"
fi
VPY="$VENV/bin/python"
WHL=${GPU_WHEELS:-.whl}
DEBS=${GPU_DEBS:-.gl}
if ! "$VPY" -c "import torch" >>"$LOG" 2>&1; then
    stop "missing: torch (the host's own CUDA build); this script installs none"
fi
if [ "$DRY" = 0 ] && ! "$VPY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    stop "the host's torch $("$VPY" -c 'import torch; print(torch.__version__)') sees no GPU; it is left as it is"
fi

# 2. the project and its dependencies, offline, from .whl (each one version; --no-deps: the host's
# own packages, torch first, are never replaced)
if [ -f "$WHL/requirements.txt" ]; then
    say "installing $(wc -l <"$WHL/requirements.txt") wheels and the project from $WHL, offline"
    "$VPY" -m pip install -q --no-index --no-deps --find-links "$WHL" -r "$WHL/requirements.txt" >>"$LOG" 2>&1 ||
        stop "the wheels in $WHL do not install here (see $LOG): run bench/gpu_host_prepare.py again for this Python"
    "$VPY" -m pip install -q --no-index --no-deps --force-reinstall --find-links "$WHL" meshtex >>"$LOG" 2>&1 ||
        stop "the project's wheel is not in $WHL (bench/gpu_host_prepare.py builds it)"
fi
# -P: what the environment has, not the checkout in the current folder
missing=$("$VPY" -P - <<'EOF' 2>>"$LOG"
import importlib
names = ["diffusers", "moderngl", "glcontext", "trimesh", "xatlas", "pydantic", "pydantic_settings",
         "fastapi", "uvicorn", "redis", "rq", "fakeredis", "pygltflib", "httpx", "transformers",
         "accelerate", "safetensors", "PIL", "pytest", "engine.pipeline.texture", "cli.main"]
gone = []
for name in names:
    try:
        importlib.import_module(name)
    except Exception:
        gone.append(name)
print(" ".join(gone))
EOF
)
[ -z "$missing" ] || stop "missing: $missing (bench/gpu_host_prepare.py, on a machine with the registries, puts their wheels in .whl/)"
"$VPY" -P -c "import pxr" >/dev/null 2>&1 || say "note: usd-core is not installed: the USDZ output is skipped on this host"

# 3. the EGL loader: the host's, else Debian's from .gl/, pointed at the NVIDIA vendor file
if ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1 '; then
    if ls "$DEBS"/*.deb >/dev/null 2>&1; then
        mkdir -p "$DEBS/root"
        for f in "$DEBS"/*.deb; do dpkg -x "$f" "$DEBS/root" || stop "dpkg -x $f failed"; done
        libs=$(dirname "$(find "$(cd "$DEBS/root" && pwd)" -name 'libEGL.so.1' | head -1)")
        export LD_LIBRARY_PATH="$libs${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
        say "EGL loader from $DEBS ($libs)"
    elif [ "$DRY" = 0 ]; then
        stop "missing: libEGL.so.1 (libglvnd's loader) and no $DEBS/*.deb beside the checkout (bench/gpu_host_prepare.py downloads them)"
    fi
fi
for vendor in /usr/share/glvnd/egl_vendor.d/10_nvidia.json /usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json \
    /etc/glvnd/egl_vendor.d/10_nvidia.json; do
    if [ -f "$vendor" ]; then
        export __EGL_VENDOR_LIBRARY_FILENAMES="$vendor"
        say "EGL vendor: $vendor"
        break
    fi
done
if [ "$DRY" = 0 ] && [ -z "${__EGL_VENDOR_LIBRARY_FILENAMES:-}" ]; then
    say "warning: no NVIDIA EGL vendor file (10_nvidia.json) found: the driver's EGL part (libEGL_nvidia.so.0) may be missing, and the GL test will say so"
fi
if [ "$INSTALL_ONLY" = 1 ]; then
    say "installed: $VPY"
    exit 0
fi

# 4. the steps, each result in the report as soon as it ends
"$VPY" bench/gpu_report.py "$REPORT" start $([ "$DRY" = 1 ] && echo --dry-run)
run_step() {  # NAME TIMEOUT RESULT_FILE COMMAND...
    local name=$1 limit=$2 result=$3
    shift 3
    # the dry run checks that each step runs and reports, on a CPU that may be shared: it allows each
    # step DRY_SLACK times its GPU timeout (the report keeps the GPU's)
    local hard=$limit
    [ "$DRY" = 1 ] && hard=$((limit * ${DRY_SLACK:-4}))
    say "$name (at most $limit s$([ "$hard" != "$limit" ] && echo "; the dry run allows $hard s"))"
    local start=$SECONDS
    timeout "$hard" "$@" >>"$LOG" 2>&1
    local rc=$?
    "$VPY" bench/gpu_report.py "$REPORT" step "$name" "$rc" "$((SECONDS - start))" "$limit" "$result" | tee -a "$LOG"
}
if [ "$DRY" = 1 ]; then
    DEVICE=cpu
    BENCH=(--smoke --mesh cup --runs "draft,standard:8@40GiB")  # each path once: auto and set budgets
    THROUGHPUT=(--faces 800 --steps 2 --views 2)
else
    DEVICE=cuda
    BENCH=()
    THROUGHPUT=()
fi
export MESHTEX_DEVICE=$DEVICE
run_step gpu_tests 120 "$OUT_DIR/gpu_tests.xml" \
    "$VPY" -m pytest -m gpu -q -p no:cacheprovider tests/engine/test_cuda.py --junitxml "$OUT_DIR/gpu_tests.xml"
run_step benchmark 300 "$OUT_DIR/gpu_sd2_full.json" \
    "$VPY" bench/gpu_sd2_full.py "${BENCH[@]}" --out "$OUT_DIR/gpu_sd2_full.json"
run_step throughput 60 "$OUT_DIR/throughput.json" \
    "$VPY" bench/bench_throughput.py --device "$DEVICE" "${THROUGHPUT[@]}" --json "$OUT_DIR/throughput.json"
run_step real 60 "$OUT_DIR/real/real_weights.json" \
    "$VPY" bench/gpu_real_weights.py "$OUT_DIR/real" --device "$DEVICE"
"$VPY" bench/gpu_report.py "$REPORT" end | tee -a "$LOG"
rc=${PIPESTATUS[0]}
say "report: $REPORT"
exit "$rc"
