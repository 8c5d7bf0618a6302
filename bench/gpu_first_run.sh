#!/usr/bin/env bash
# The first GPU run, from a bare checkout on a CUDA host: set up, run the suite's gpu-marked tests, run
# the full-size benchmark's three runs (standard at 8 and 16 views, draft), and write one JSON report.
# Sized to end within 10 minutes on one H100 (the tests ~2 min, the benchmark ~3-5 min).
#
#   bash bench/gpu_first_run.sh [OUT_DIR]        # default: $OUT, else bench/out
#
# Python: $PYTHON, else python3. torch: the interpreter's own when it sees a GPU; else the CUDA build
# is installed from the package index. The project and pytest are installed into that interpreter
# (editable); on a host without an index, put their wheels in .whl/ (pip download ... -d .whl) and
# they install from there, offline. The NVIDIA driver's EGL library must be installed (the GL test
# and the benchmark refuse to report figures from a CPU rasterizer).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT_DIR=${1:-${OUT:-bench/out}}
mkdir -p "$OUT_DIR"
PY=${PYTHON:-python3}
LOG="$OUT_DIR/gpu_first_run.log"
: >"$LOG"
say() { echo "gpu_first_run: $*" | tee -a "$LOG"; }

pip_install() {
    if [ -d .whl ]; then
        "$PY" -m pip install -q --no-index --find-links .whl "$@"
    else
        "$PY" -m pip install -q "$@"
    fi
}

if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi >/dev/null 2>&1; then
    say "no NVIDIA GPU on this host (nvidia-smi fails): nothing to run"
    exit 2
fi

# 1. torch with CUDA
if ! "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)" >/dev/null 2>&1; then
    say "no CUDA-enabled torch in $PY: installing the CUDA build"
    pip_install --upgrade --force-reinstall "torch>=2.4" 2>&1 | tee -a "$LOG"
fi
"$PY" -c "import sys, torch; assert torch.cuda.is_available(), 'torch sees no GPU'; print('torch', torch.__version__, torch.cuda.get_device_name(0))" 2>&1 | tee -a "$LOG" || exit 1

# 2. the project (its pins; torch as found) and pytest
if ! "$PY" -c "import diffusers, moderngl, engine.pipeline.texture, service.domain.settings" >/dev/null 2>&1; then
    say "installing the project"
    pip_install -e . pytest 2>&1 | tee -a "$LOG"
fi

# 3. the gpu-marked tests (CUDA kernels, EGL on the NVIDIA device, fp16 loading, the budget on CUDA)
say "gpu tests"
timeout 300 "$PY" -m pytest -m gpu -q -p no:cacheprovider tests/engine/test_cuda.py \
    --junitxml "$OUT_DIR/gpu_tests.xml" 2>&1 | tee -a "$LOG"
tests_rc=${PIPESTATUS[0]}

# 4. the full-size benchmark, under the worker's own settings (deterministic kernels, memory budget)
say "benchmark"
timeout 420 "$PY" bench/gpu_sd2_full.py --out "$OUT_DIR/gpu_sd2_full.json" 2>&1 | tee -a "$LOG"
bench_rc=${PIPESTATUS[0]}

# 4b. throughput of the embedded serve (a preparation and a model thread) on this host: T1 and T4
say "throughput"
timeout 150 "$PY" bench/bench_throughput.py --device cuda:0 --json "$OUT_DIR/throughput.json" 2>&1 | tee -a "$LOG"

# 5. one report
"$PY" - "$OUT_DIR" "$tests_rc" "$bench_rc" <<'EOF' 2>&1 | tee -a "$LOG"
import json, subprocess, sys, xml.etree.ElementTree as ET
from pathlib import Path

out, tests_rc, bench_rc = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
report = {"tests_rc": tests_rc, "bench_rc": bench_rc}
try:
    report["nvidia_smi"] = subprocess.run(
        ["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
        capture_output=True, text=True, timeout=30,
    ).stdout.strip()
except (OSError, subprocess.SubprocessError) as exc:
    report["nvidia_smi"] = f"unavailable: {exc}"
xml = out / "gpu_tests.xml"
if xml.is_file():
    suite = ET.parse(xml).getroot()
    suite = suite.find("testsuite") if suite.tag == "testsuites" else suite
    report["tests"] = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
    report["tests"]["failed"] = [
        f"{c.get('classname')}::{c.get('name')}"
        for c in suite.iter("testcase")
        if c.find("failure") is not None or c.find("error") is not None
    ]
bench = out / "gpu_sd2_full.json"
report["benchmark"] = json.loads(bench.read_text()) if bench.is_file() else None
thr = out / "throughput.json"
report["throughput"] = json.loads(thr.read_text()) if thr.is_file() else None
(out / "gpu_first_run.json").write_text(json.dumps(report, indent=2) + "\n")
runs = (report["benchmark"] or {}).get("runs", [])
print(json.dumps({"tests": report.get("tests"), "verdicts": {r["run"]: r["verdict"] for r in runs}}, indent=2))
EOF
say "report: $OUT_DIR/gpu_first_run.json"
[ "$tests_rc" -eq 0 ] && [ "$bench_rc" -eq 0 ]
